"""xsim bench: the sweep plan comes from each backend's own settings, cells are checkpointed and
resumed, the Pareto front and the time-to-1-degree are what they claim. Tiny configs: roll 20,
2 rings (147 vertices), Warp (the fastest here) for the runs that are timed."""

from __future__ import annotations

import json

import pytest

from xsim.backends.base import get_backend, installed_backends
from xsim.studies.bench import (BenchConfig, pareto_front, plan_cells, plot_bench, run_bench, run_cell, run_effect_cell,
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
    cfg = BenchConfig(backends=["warp"], rolls_deg=[20.0], rings=[2], base_rings=2, dt_factors=[1, 2],
                      substeps_factors=[1], iterations_factors=[1], effects=False)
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


@pytest.mark.parametrize("backend", installed_backends())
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
