"""Progress of a roll and of ``xsim validate``; engines' C-level banners kept off the output.

Cheap: the static backend on a 2-ring sheet, and one Warp roll of that sheet with short stages in
a subprocess (a fresh process, so Warp loads there and prints what it prints on a cold start).
"""

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from xsim.backends.static import StaticBackend
from xsim.roll import RollProgress, roll_to_rest
from xsim.scene import roll_scene
from xsim.studies.validate import RollEta, ValidateProgress, validate

CHEAP = {"stage_s": 0.02, "settle_s": 0.25, "hand.sheet.rings": 2, "hand.sheet.rim_steps": 24}


def tiny(roll: float):
    return roll_scene(roll).with_updates(**CHEAP)


@pytest.fixture(scope="module")
def static_roll(tmp_path_factory):
    scene = tiny(60)
    seen: list[RollProgress] = []
    with pytest.MonkeyPatch.context() as mp:  # the static minima cached in a fresh folder
        mp.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("xdg")))
        result = roll_to_rest(StaticBackend.build(scene), seen.append)
        plain = roll_to_rest(StaticBackend.build(scene))
    return scene, seen, result, plain


def test_roll_reports_each_stage_in_order_and_ends_at_the_total(static_roll):
    scene, seen, result, _ = static_roll
    n = scene.hand_model().schedule.steps
    assert n > 1
    staged = [p.stage for p in seen if not p.settling]
    assert staged == list(range(1, n + 1))  # once per stage, as it starts
    assert all(p.n_stages == n for p in seen)
    settle = [p for p in seen if p.settling]
    assert len(settle) >= 3  # a few times during the settle
    assert [p.stage for p in settle] == [n] * len(settle)
    sims = [p.sim_s for p in seen]
    assert sims[0] == 0 and all(b >= a for a, b in zip(sims, sims[1:]))
    walls = [p.wall_s for p in seen]
    assert all(b >= a for a, b in zip(walls, walls[1:]))
    total = n * scene.stage_s + scene.settle_s
    assert seen[-1].total_sim_s == pytest.approx(total)
    assert seen[-1].sim_s == pytest.approx(seen[-1].total_sim_s)
    assert seen[-1].sim_s == pytest.approx(result.sim_s)  # the simulation's own clock agrees


def test_the_callback_changes_nothing(static_roll):
    _, _, result, plain = static_roll
    assert result.steps == plain.steps
    np.testing.assert_allclose(result.sheet["vertices"], plain.sheet["vertices"], atol=0)
    assert result.half_angle_deg == plain.half_angle_deg


def test_eta_is_measured_after_the_first_stage():
    eta = RollEta()
    p = RollProgress(stage=1, n_stages=4, settling=False, sim_s=0.0, total_sim_s=1.0, wall_s=0.0)
    assert eta(p) is None
    # the first stage took 20 s (compiling), then 0.1 s simulated per 2 s of wall time
    assert eta(replace(p, stage=2, sim_s=0.1, wall_s=20.0)) is None
    assert eta(replace(p, stage=3, sim_s=0.3, wall_s=24.0)) == pytest.approx(0.7 / 0.2 * 4.0)


def test_progress_text_says_stage_time_eta_and_the_cold_start():
    r = RollProgress(stage=3, n_stages=7, settling=False, sim_s=0.2, total_sim_s=1.2, wall_s=5.0)
    t = ValidateProgress("mujoco", 1, 2, "rolling", r, eta_s=12.4).text
    assert t == "stage 3 of 7, 0.20 of 1.20 s simulated, ETA 12 s"
    cold = ValidateProgress("warp", 2, 2, "rolling", replace(r, stage=1, sim_s=0.0), note="compiling").text
    assert cold.startswith("stage 1 of 7") and "compiling" in cold
    assert ValidateProgress("warp", 2, 2, "rolling", replace(r, settling=True)).text.startswith("settling")
    assert ValidateProgress("x", 1, 1, "done", replace(r, wall_s=3.21)).text == "done in 3.2 s"


def test_validate_tells_each_backend_from_building_to_done(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    seen: list[ValidateProgress] = []
    doc = validate(tiny(60), ["static", "nosuch"], progress=seen.append)
    states = [(p.backend, p.state) for p in seen]
    assert states[0] == ("static", "building")
    assert ("static", "done") in states and ("nosuch", "refused") in states
    rolling = [p for p in seen if p.state == "rolling"]
    assert rolling and all(p.backend == "static" and p.index == 1 and p.n_backends == 2 for p in rolling)
    assert "engine_messages" in doc


def _xsim(cache, *args) -> subprocess.CompletedProcess:
    """xsim in a subprocess; ``cache``: a fresh XDG cache folder (the static minima), or None to keep
    the user's (Warp's compiled kernels live there too: a fresh one recompiles them, ~1 min)."""
    env = {**os.environ, "COLUMNS": "80"}
    if cache is not None:
        env["XDG_CACHE_HOME"] = str(cache)
    return subprocess.run([sys.executable, "-m", "xsim", *args], capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def tiny_scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.json"
    path.write_text(json.dumps(tiny(60).model_dump()))
    return path


def test_warp_validate_prints_no_cuda_driver_warning(tiny_scene_file, tmp_path):
    pytest.importorskip("warp")
    out = tmp_path / "v.json"
    proc = _xsim(None, "validate", "--scene", str(tiny_scene_file), "--backend", "warp", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    both = proc.stdout + proc.stderr
    assert "CUDA driver" not in both and "Warp CUDA" not in both
    assert "warp" in proc.stdout  # the table row is there
    doc = json.loads(out.read_text())
    import warp as wp  # noqa: F401  (loaded here only to know what Warp says on this machine)

    if not wp.is_cuda_available():  # what it printed is kept in the document, not lost
        assert any("CUDA" in m for m in doc["engine_messages"].get("warp", []))


def test_pybullet_banner_stays_off_the_output(tiny_scene_file, tmp_path):
    pytest.importorskip("pybullet")
    proc = _xsim(tmp_path, "validate", "--scene", str(tiny_scene_file), "--backend", "pybullet", "--backend", "static")
    assert proc.returncode == 0, proc.stderr
    assert "build time" not in proc.stdout + proc.stderr
    assert "pybullet" in proc.stdout


def test_captured_keeps_c_level_writes_off_the_descriptors(capfd):
    from xsim.backends import native_output

    with native_output.captured("probe", drop=[r"^banner "]):
        os.write(1, b"banner of no interest\n")
        os.write(2, b"probe warning: kept\n")
    print("after")
    out, err = capfd.readouterr()
    assert "banner" not in out and "probe warning" not in err and out == "after\n"
    assert native_output.messages()["probe"] == ["probe warning: kept"]
