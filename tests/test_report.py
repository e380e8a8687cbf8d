"""xsim report: a self-contained HTML file whose every image is embedded and decodes, with the
reference values and their sources, engine settings, and sim-to-sim gaps highlighted.

Built from synthetic result documents (no simulation): two backends' sheets at roll 60, one on
the developable cone and one perturbed; a bench and a stability document; a scoop-like result.
"""

from __future__ import annotations

import base64
import io
import json
import tomllib
from html.parser import HTMLParser

import numpy as np
import pytest

from xsim.cli import main
from xsim.studies.report import REFERENCE_DIR, build_report
from xsim.scene import roll_scene
from xsim.studies.select import select_backend
from xsim.studies.validate import pairwise_gaps


def _validate_doc() -> dict:
    scene = roll_scene(60).with_updates(**{"hand.sheet.rings": 2})
    hand = scene.hand_model()
    x = hand.cone.positions(hand.mesh)
    rng = np.random.default_rng(0)
    ideal = hand.cone.summary()

    def run(name, verts, half, wall):
        err = {"half_angle_deg": half - ideal["half_angle_deg"], "rim_diameter_mm": 0.3, "depth_mm": 0.1}
        return {"backend": name, "half_angle_deg": half, "rim_diameter_mm": ideal["rim_diameter_mm"] + 0.3,
                "depth_mm": ideal["depth_mm"], "out_of_round_mm": 1.0, "apex_offset_mm": 0.2, "wall_s": wall,
                "sim_s": 1.7, "steps": 1700, "stable": True, "settled": True, "half_angle_drift_deg_per_s": 0.0,
                "settings": {"dt": 0.001, "solver": "CG"}, "version": f"{name}-9.9",
                "deviations": [{"what": "spring stiffness", "asked": 1.0, "used": 0.5, "why": "explicit"}],
                "sheet": {"vertices": verts.tolist(), "faces": hand.mesh.faces.tolist()},
                "error_vs_ideal": err, "error_vs_reference": err}

    backends = {"mujoco": run("mujoco", x, 56.3, 30.0),
                "warp": run("warp", x + rng.normal(0, 4e-3, x.shape), 53.0, 3.0)}
    return {"roll_deg": 60.0, "ideal": ideal,
            "reference": {"file": str(REFERENCE_DIR / "deformation.toml"), "roll_deg": 60.0, "half_angle_deg": 56.4427,
                          "rim_diameter_mm": 83.3333, "depth_mm": 27.6385,
                          "source": "derived from the developable-cone model"},
            "backends": backends, "pairwise": pairwise_gaps(backends, hand), "scene": scene.model_dump()}


def _bench_doc() -> dict:
    cells = {}
    for name, base_wall, base_err in (("mujoco", 10.0, 0.2), ("warp", 1.0, 0.8)):
        for label, f in (("finest", 4.0), ("default", 1.0), ("dt=2", 0.5)):
            cid = f"{name}|roll60|{label}"
            cells[cid] = {"id": cid, "backend": name, "roll_deg": 60.0, "label": label, "axis": None, "rings": 2,
                          "settings": {}, "status": "ok", "stable": True, "settled": True,
                          "half_angle_deg": 56.4 + base_err / f, "half_angle_err_vs_cone_deg": base_err / f,
                          "chamfer_vs_cone_mm": 1.0, "wall_s": base_wall * f, "n_vertices": 147,
                          "out_of_round_mm": 1.0}
    cells["warp|roll60|dt=8"] = {"id": "warp|roll60|dt=8", "backend": "warp", "roll_deg": 60.0, "label": "dt=8",
                                 "axis": "dt", "rings": 2, "settings": {"dt": 0.008}, "status": "failed",
                                 "reason": "non-finite positions in stage 3", "stable": False, "wall_s": 0.2}
    effects = {"mujoco|roll60|effect:friction": {"backend": "mujoco", "effect": "friction", "phase": "hold",
                                                 "status": "ok", "with": {"wall_per_sim_s": 4.0},
                                                 "without": {"wall_per_sim_s": 2.0}, "cost_ratio": 2.0},
               "warp|roll60|effect:sheet_self_collision": {"backend": "warp", "effect": "sheet_self_collision",
                                                           "phase": "roll", "status": "refused",
                                                           "reason": "backend 'warp' cannot simulate it"}}
    return {"kind": "bench", "config": {"gravity": True}, "cells": cells, "effects": effects,
            "versions": {"mujoco": {"version": "4.0.1", "default_settings": {"dt": 0.00025}},
                         "warp": {"version": "warp-lang 1.20.1", "default_settings": {"dt": 0.001}}}}


def _stability_doc() -> dict:
    cells = {
        "roll_20|mujoco": {"case": "roll_20", "backend": "mujoco", "status": "ok", "half_angle_deg": 70.5,
                           "half_angle_err_deg": -0.3, "max_link_gap_mm": 0.2, "wall_s": 8.0},
        "roll_20|warp": {"case": "roll_20", "backend": "warp", "status": "ok", "half_angle_deg": 70.9,
                         "half_angle_err_deg": 0.1, "max_link_gap_mm": 0.1, "wall_s": 1.0},
        "dt_4ms|mujoco": {"case": "dt_4ms", "backend": "mujoco", "status": "constraint violation",
                          "half_angle_deg": 50.2, "half_angle_err_deg": -6.2, "max_link_gap_mm": 7.5, "wall_s": 1.0,
                          "reason": "link gap 7.50 mm > 1.0 mm"},
        "dt_4ms|warp": {"case": "dt_4ms", "backend": "warp", "status": "refused", "reason": "cannot"},
    }
    return {"kind": "stability", "config": {"backends": ["mujoco", "warp"], "roll_deg": 60, "rings": 2},
            "tolerances": {"link_gap_mm": 1.0, "penetration_mm": 2.0},
            "cases": {"roll_20": {"what": "roll 20", "kind": "roll", "default_settings": True},
                      "dt_4ms": {"what": "time step 4 ms", "kind": "roll", "default_settings": False}},
            "cells": cells}


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.bad_cells = [], []
        self._in_bad = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.srcs.append(a.get("src", ""))
        if tag == "td" and a.get("class") == "bad":
            self._in_bad = True

    def handle_data(self, data):
        if self._in_bad:
            self.bad_cells.append(data)
            self._in_bad = False


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    paths = []
    for name, doc in (("validate.json", _validate_doc()), ("bench.json", _bench_doc()),
                      ("stability.json", _stability_doc()),
                      ("select.json", select_backend([_validate_doc()])),
                      ("scoop.json", {"kind": "scoop", "results": [{"backend": "mujoco", "scooped": 7, "n_particles": 10}]})):
        (d / name).write_text(json.dumps(doc))
        paths.append(d / name)
    summary = build_report(paths, d / "out")
    return d / "out", summary


def test_every_image_in_the_html_is_embedded_and_decodes_as_a_png(report):
    import matplotlib.image as mpimg

    out, summary = report
    p = _Images()
    p.feed((out / "report.html").read_text())
    assert len(p.srcs) == len(summary["images"]) >= 5  # bars, side by side, overlay, bench plot, ...
    for src in p.srcs:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(io.BytesIO(png), format="png")
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert float(np.std(img)) > 0.01  # not blank


def test_markdown_and_json_sit_beside_the_html_with_the_same_images(report):
    out, summary = report
    md = (out / "report.md").read_text()
    for rel in summary["images"]:
        assert f"]({rel})" in md and (out / rel).is_file()
    doc = json.loads((out / "report.json").read_text())
    assert doc["kind"] == "report" and [k["kind"] for k in doc["inputs"]] == ["validate", "bench", "stability", "select", "scoop"]


def test_every_shipped_reference_value_is_shown_with_its_source(report):
    out, _ = report
    html = (out / "report.html").read_text()
    for path in REFERENCE_DIR.glob("*.toml"):
        data = tomllib.loads(path.read_text())
        for entry in data.get("deformation", []):
            assert f"{entry['half_angle_deg']:.6g}" in html
        for table in data.values():
            if isinstance(table, dict) and "source" in table:
                assert table["source"].replace('"', "&quot;") in html.replace("&#x27;", "'")


def test_sim_to_sim_gaps_beyond_tolerance_are_highlighted(report):
    out, _ = report
    p = _Images()
    p.feed((out / "report.html").read_text())
    # warp's half-angle is 3.4 deg off the cone and 3.3 deg off mujoco: both marked bad
    assert "+3.30" in p.bad_cells or "-3.30" in p.bad_cells
    assert "constraint violation, 50.2 deg (-6.2), gap 7.50 mm, 1 s (link gap 7.50 mm > 1.0 mm)" in p.bad_cells


def test_engine_versions_settings_and_deviations_are_listed(report):
    out, _ = report
    html = (out / "report.html").read_text()
    assert "mujoco-9.9" in html and "dt=0.001, solver=CG" in html and "asked 1.0, used 0.5" in html
    assert "warp-lang 1.20.1" in html


def test_the_recommendation_and_its_reasons_are_in_the_report(report):
    out, _ = report
    html = (out / "report.html").read_text()
    assert "Recommended backend: mujoco" in html and "within tolerance" in html


def test_report_says_how_the_3d_views_were_rendered(report):
    _, summary = report
    assert summary["renderer"] and summary["renderer"][0].split()[0] in ("pyvista", "matplotlib")


def test_matplotlib_fallback_still_gives_every_image(tmp_path):
    v = tmp_path / "v.json"
    v.write_text(json.dumps(_validate_doc()))
    summary = build_report([v], tmp_path / "o", renderer=(False, "forced for the test"))
    assert summary["renderer"] == ["matplotlib 3D (forced for the test)"]
    assert all((tmp_path / "o" / rel).stat().st_size > 1000 for rel in summary["images"])


def test_report_cli_missing_file_is_one_line_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["report", str(tmp_path / "nope.json"), "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("xsim: error:") and "nope.json" in err and "\n" not in err


def test_stability_results_split_over_files_make_one_table(tmp_path):
    a, b = _stability_doc(), _stability_doc()
    b["cases"] = {"rice": {"what": "cup: rice", "kind": "cup", "default_settings": True}}
    b["cells"] = {"rice|mujoco": {"case": "rice", "backend": "mujoco", "status": "penetration", "half_angle_deg": 56.0,
                                  "half_angle_err_deg": -0.4, "max_link_gap_mm": 0.1, "max_penetration_mm": 3.5,
                                  "n_balls": 300, "kept": 250, "wall_s": 90.0, "reason": "penetration 3.50 mm"}}
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    summary = build_report([tmp_path / "a.json", tmp_path / "b.json"], tmp_path / "o")
    stab = [s for s in summary["sections"] if s["title"].startswith("Hard-case")]
    assert len(stab) == 1 and "a.json + b.json" in stab[0]["title"]
    rows = {r[0]: r for r in stab[0]["tables"][0]["rows"]}
    assert set(rows) == {"roll_20", "dt_4ms *", "rice"}
    assert rows["rice"][2].startswith("penetration, 56.0 deg (-0.4), gap 0.10 mm, pen 3.5 mm, kept 250/300")
