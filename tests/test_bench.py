"""xsim bench: the sweep plan comes from each backend's own settings, cells are checkpointed and
resumed, the Pareto front and the time-to-1-degree are what they claim, and every cell is measured
against the shared model's static minimum. Tiny configs: roll 20,
2 rings (147 vertices), Warp (the fastest here) for the runs that are timed."""

from __future__ import annotations

import json

import pytest

from xsim.backends.base import get_backend, installed_backends
from xsim.studies.bench import (CELL_VERSION, MODEL_KEYS, MODEL_TARGETS, BenchConfig, cheapest_within, model_result,
                                pareto_front, plan_cells, plot_bench, run_bench, run_cell, run_effect_cell,
                                time_to_error)


def test_plan_sweeps_each_settings_axis_the_backend_has_and_a_finest_cell():
    cfg = BenchConfig(backends=installed_backends(), rings=[2, 3], dt_factors=[0.5, 1, 2], substeps_factors=[1, 2],
                      iterations_factors=[1, 2])
    cells = plan_cells(cfg)
    for name in installed_backends():
        mine = [c for c in cells if c["backend"] == name]
        defaults = get_backend(name).default_settings()
        axes = {c["axis"] for c in mine}
        assert {"finest", "rings"} <= axes
        for axis in ("dt", "substeps", "iterations"):
            assert (axis in axes) == (axis in defaults and not isinstance(defaults[axis], (bool, str))), (name, axis)
        finest = next(c for c in mine if c["label"] == "finest")
        assert finest["settings"]["dt"] == pytest.approx(0.5 * defaults["dt"])
        assert finest["rings"] == 4  # the default (4) joins the sweep and is the finest here
        assert len({c["id"] for c in mine}) == len(mine)


def test_pareto_front_keeps_only_points_no_other_beats_on_both():
    pts = [(1.0, 5.0), (2.0, 1.0), (3.0, 2.0), (0.5, 9.0), (2.0, 1.0 + 1e-9), (float("nan"), 0.0)]
    assert pareto_front(pts) == [3, 0, 1]


def test_time_to_error_is_the_cheapest_settled_cell_within_the_target():
    cells = [{"status": "ok", "settled": True, "e": 0.5, "wall_s": 9.0, "label": "a"},
             {"status": "ok", "settled": True, "e": -0.9, "wall_s": 4.0, "label": "b"},
             {"status": "ok", "settled": False, "e": 0.1, "wall_s": 1.0, "label": "c"},
             {"status": "failed", "settled": False, "e": 0.0, "wall_s": 0.5, "label": "d"},
             {"status": "ok", "settled": True, "e": 1.5, "wall_s": 0.2, "label": "e"}]
    assert time_to_error(cells, "e")["label"] == "b"
    assert time_to_error(cells, "e", target=0.05) is None


def test_bench_checkpoints_every_cell_and_resumes_without_rerunning(tmp_path):
    out = tmp_path / "bench.json"
    # held by the apex: on 2 rings Warp's gripped roll 20 sits 1.1 deg from the model (71.91 deg
    # against 70.82; 0.24 deg on the default 4 rings: XPBD softer on a coarse mesh, README)
    cfg = BenchConfig(backends=["warp"], rolls_deg=[20.0], rings=[2], base_rings=2, dt_factors=[1, 2],
                      substeps_factors=[1], iterations_factors=[1], effects=False, grip=False)
    lacking = [e for e in ("sheet_self_collision", "container_contact") if e not in get_backend("warp").CAPABILITIES]
    if lacking:  # a refused effect cell costs nothing and must be resumed too
        cfg.effects = True
        import xsim.studies.bench as bench

        effect_cases = bench.EFFECT_CASES
        bench.EFFECT_CASES = {lacking[0]: effect_cases[lacking[0]]}
    seen = []

    def progress(i, n, cid):
        on_disk = json.loads(out.read_text())["cells"] if out.exists() else {}
        seen.append(len(on_disk))

    try:
        doc = run_bench(cfg, out, progress=progress)
        again = run_bench(cfg, out, progress=lambda *a: pytest.fail("a finished cell was run again"))
    finally:
        if lacking:
            bench.EFFECT_CASES = effect_cases
    assert seen[:2] == [0, 1]  # the file held every finished cell before the next one started
    assert set(doc["cells"]) == {"warp|roll20|finest", "warp|roll20|dt=0.002"}
    fin = doc["cells"]["warp|roll20|finest"]
    assert fin["status"] == "ok" and fin["half_angle_err_vs_finest_deg"] == 0.0
    assert abs(fin["half_angle_err_vs_cone_deg"]) < 1.0 and fin["wall_s"] > 0
    coarse = doc["cells"]["warp|roll20|dt=0.002"]
    assert coarse["chamfer_vs_finest_mm"] >= 0 and coarse["sheet"] is None  # only the finest keeps its sheet
    assert again["resumed"] == 2 + len(doc["effects"])
    assert again["cells"]["warp|roll20|finest"]["wall_s"] == fin["wall_s"]
    plot_bench(again, 20.0, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000


def _bench_rows():
    """Every installed backend; -m slow for one whose rolls are slow claims (a roll cell steps it)."""
    return [pytest.param(b, marks=[pytest.mark.slow] if "roll_bucket" in get_backend(b).SLOW_CLAIMS else [], id=b)
            for b in installed_backends()]


@pytest.mark.parametrize("backend", _bench_rows())
def test_a_bench_cell_runs_and_is_classified_on_every_backend(backend):
    dt = 4 * get_backend(backend).default_settings()["dt"]
    cell = {"id": "x", "backend": backend, "roll_deg": 20.0, "label": "dt", "axis": "dt", "rings": 2,
            "settings": {"dt": dt}}
    r = run_cell(cell)
    assert r["status"] in ("ok", "failed"), r.get("reason")
    assert r["wall_s"] > 0 and r["settings_used"]["dt"] == pytest.approx(dt)
    if r["status"] == "ok":
        assert r["chamfer_vs_cone_mm"] >= 0


def test_an_effect_the_backend_cannot_do_is_a_refused_result():
    from xsim.scene import EFFECTS

    lacking = [(b, e) for b in installed_backends() for e in ("sheet_self_collision", "container_contact")
               if e not in get_backend(b).CAPABILITIES and e in EFFECTS]
    if not lacking:
        pytest.skip("every installed backend can do every optional effect")
    b, e = lacking[0]
    r = run_effect_cell(b, e, 20.0, BenchConfig(backends=[b], effect_rings=2))
    assert r["status"] == "refused" and e in r["reason"]


@pytest.mark.slow
@pytest.mark.parametrize("backend", installed_backends())
def test_friction_effect_cost_is_measured(backend):
    r = run_effect_cell(backend, "friction", 20.0, BenchConfig(backends=[backend], effect_rings=2, effect_hold_s=0.2))
    assert r["status"] in ("ok", "failed", "refused")
    if r["status"] == "ok":
        assert r["cost_ratio"] > 0


# ---- against the shared model -----------------------------------------------------------------
@pytest.fixture(scope="module")
def warp_cell():
    """Warp's default cell at roll 20 on a 2-ring sheet (about 4 s of CPU)."""
    if "warp" not in installed_backends():
        pytest.skip("warp is not installed")
    return run_cell({"id": "x", "backend": "warp", "roll_deg": 20.0, "label": "default", "axis": None, "rings": 2,
                     "settings": {}})


def test_a_cell_carries_its_errors_against_the_model_as_differences_of_the_two_results(warp_cell):
    c, m = warp_cell, model_result(20.0, 2)
    assert c["status"] == "ok" and m["status"] == "ok" and c["model"]["backend"] == m["backend"]
    for key, model_key in (("half_angle_err_vs_model_deg", "half_angle_deg"), ("rim_err_vs_model_mm", "rim_diameter_mm"),
                           ("out_of_round_err_vs_model_mm", "out_of_round_mm"), ("axis_tilt_err_vs_model_deg", "axis_tilt_deg")):
        assert c[key] == pytest.approx(c[model_key] - m[model_key], abs=1e-12), key
    # Warp's default at roll 20 is near the model (0.02 deg, 0.01 mm, 0.01 mm measured), not on it
    assert 0 < c["chamfer_aligned_vs_model_mm"] < 1.0 and c["chamfer_vs_model_mm"] > 0
    assert c["cpu_s"] > 0 and c["wall_s"] > 0


def test_the_model_is_a_minimum_of_elastic_plus_gravity_energy_and_the_ratio_is_the_elastic_part(warp_cell):
    """The static minimum minimises elastic energy plus gravity potential: the cell's sheet (its
    linked vertices merged as in the model) has no less of that total; the bench's ratio is the
    elastic part alone, recomputed here from the stored sheet (rounded to 0.1 um)."""
    import numpy as np

    from xsim.backends.static import reduced_sheet
    from xsim.hand_models import reference_energy
    from xsim.scene import roll_scene

    c, m = warp_cell, model_result(20.0, 2)
    scene = roll_scene(20.0).with_updates(**{"hand.sheet.rings": 2})
    hand = scene.hand_model()
    red = reduced_sheet(scene, hand)
    totals = []
    for x in (np.asarray(c["sheet"]["vertices"]), np.asarray(m["sheet"]["vertices"])):
        red.set_held(x)
        totals.append(red.energy_and_gradient(red.reduce(x))[0])
    assert totals[0] >= totals[1]
    elastic = reference_energy(np.asarray(c["sheet"]["vertices"]), hand.params)
    assert c["elastic_energy_ratio_vs_model"] == pytest.approx(elastic / m["elastic_energy_J"], rel=1e-3)
    # measured: 2.01 at the default 10 substeps x 2 iterations (XPBD leaves elastic energy unrelaxed)
    assert c["elastic_energy_ratio_vs_model"] > 1.0


def test_the_model_against_itself_has_no_error_and_an_energy_ratio_of_one():
    c = run_cell({"id": "x", "backend": "static", "roll_deg": 20.0, "label": "default", "axis": None, "rings": 2,
                  "settings": {}})
    assert c["status"] == "ok" and c["cell_version"] == CELL_VERSION
    for key in ("half_angle_err_vs_model_deg", "rim_err_vs_model_mm", "out_of_round_err_vs_model_mm"):
        assert c[key] == 0.0
    assert c["elastic_energy_ratio_vs_model"] == pytest.approx(1.0, abs=1e-12)
    assert c["chamfer_vs_model_mm"] == pytest.approx(0.0, abs=1e-9)


def test_a_grid_plans_every_combination_of_its_axes_once():
    cfg = BenchConfig(backends=["warp"], rings=[2], base_rings=2, dt_factors=[0.5, 1], substeps_factors=[0.5, 1, 2],
                      iterations_factors=[0.5, 1, 2], grid=["substeps", "iterations"])
    cells = plan_cells(cfg)
    d = get_backend("warp").default_settings()
    combos = {(c["settings"].get("substeps", d["substeps"]), c["settings"].get("iterations", d["iterations"]))
              for c in cells if c["rings"] == 2 and c["settings"].get("dt", d["dt"]) == d["dt"]}
    s, i = d["substeps"], d["iterations"]
    assert combos == {(a, b) for a in (s // 2, s, 2 * s) for b in (i // 2, i, 2 * i)}
    assert len({(c["rings"], json.dumps(c["settings"], sort_keys=True)) for c in cells}) == len(cells)
    # dt stays a one-axis sweep at the default substeps and iterations
    assert [c["settings"] for c in cells if "dt" in c["settings"] and c["label"] != "finest"] == [{"dt": 0.5 * d["dt"]}]
    with pytest.raises(ValueError, match="rings"):
        plan_cells(BenchConfig(backends=["warp"], grid=["rings", "dt"]))


def test_cheapest_within_takes_every_target_at_once_and_settled_as_time_to_error_does():
    cells = [{"status": "ok", "settled": True, "a": 0.1, "b": 0.5, "cpu_s": 1.0, "wall_s": 9.0, "label": "a-only"},
             {"status": "ok", "settled": True, "a": 0.2, "b": -0.2, "cpu_s": 5.0, "wall_s": 5.0, "label": "both"},
             {"status": "ok", "settled": False, "a": 0.0, "b": 0.0, "cpu_s": 2.0, "wall_s": 2.0, "label": "unsettled"}]
    assert cheapest_within(cells, {"a": 0.3, "b": 0.3})["label"] == "both"
    assert cheapest_within(cells, {"a": 0.3, "b": 0.3}, settled=False)["label"] == "unsettled"
    assert cheapest_within(cells, {"a": 0.3})["label"] == "a-only"  # by CPU time, not wall time
    assert time_to_error(cells, "a", 0.3)["label"] == "both"  # by wall time
    assert time_to_error(cells, "a", 0.3, cost="cpu_s")["label"] == "a-only"


def test_a_cell_from_before_the_model_comparison_is_stale_and_rerun(tmp_path):
    out = tmp_path / "bench.json"
    cfg = BenchConfig(backends=["static"], rolls_deg=[20.0], rings=[2], base_rings=2, dt_factors=[1], effects=False)
    doc = run_bench(cfg, out)
    assert set(doc["cells"]) == {"static|roll20|finest"}
    old = json.loads(out.read_text())
    cell = old["cells"]["static|roll20|finest"]
    for key in ("cell_version", "cpu_s", "model", *MODEL_KEYS, "chamfer_vs_model_mm", "elastic_energy_ratio_vs_model"):
        cell.pop(key)
    out.write_text(json.dumps(old))
    ran = []
    again = run_bench(cfg, out, progress=lambda i, n, cid: ran.append(cid))
    assert ran == ["static|roll20|finest"] and again["resumed"] == 0
    assert again["cells"]["static|roll20|finest"]["half_angle_err_vs_model_deg"] == 0.0
    third = run_bench(cfg, out, progress=lambda *a: pytest.fail("a current cell was run again"))
    assert third["resumed"] == 1
    s = third["summary"]["within_model_targets"]["static"]["20"]
    assert s["targets"] == MODEL_TARGETS and s["any"]["label"] == "finest"


def test_bench_refuses_a_grid_of_one_axis_in_one_line():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "xsim", "bench", "--grid", "substeps"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "--grid" in p.stderr and len(p.stderr.strip().splitlines()) == 1
