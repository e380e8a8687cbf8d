"""The sensitivity study: what it varies per engine, its ranking, resume and the batch path."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from _harness import xsim

from xsim.studies import sensitivity as S


def _fake_result(scene):
    """A stand-in rollout whose count depends on friction and speed only (no physics)."""
    scooped = 5 + round(10 * (scene.balls.friction - 0.5)) + (1 if scene.trajectory.speed < 0.1 else 0) \
        + scene.balls.seed % 2
    return SimpleNamespace(scooped=scooped, scooped_g=1.8 * scooped, overflow=0, remaining=10 - scooped,
                           through_sheet=0, collision=0, unreached=0, loss=-scooped / 10, verdict="ok", failure=None,
                           wall_s=0.01, cpu_s=0.01, roll_bucket_deg=scene.hand.roll_deg)


def test_each_variant_changes_only_its_parameter():
    params = S.parameters_for("mujoco", "10-balls")
    plan = S.plan_rollouts("mujoco", "bowl-medium", "10-balls", {"seed": None}, 1, params)
    base = plan[0]["scene"].model_dump()
    assert plan[0]["parameter"] == "base" and len(plan) == 1 + sum(len(p.values) for p in params)
    for r in plan[1:]:
        changed = {k for k in ("balls", "hand", "trajectory", "settings") if r["scene"].model_dump()[k] != base[k]}
        expected = {"contact": "settings", "friction": "balls", "ball": "balls", "sheet": "hand", "speed": "trajectory"}
        assert changed == {next(v for k, v in expected.items() if r["parameter"].startswith(k))}, r["key"]
    timeconst = next(r for r in plan if r["key"] == "seed|contact_timeconst=8|0")["scene"]
    assert timeconst.settings["mujoco"]["contact_solref"] == [0.008, 1.0]  # the damping ratio kept at its default


def test_engines_vary_only_what_they_read():
    assert {p.name for p in S.parameters_for("warp", "10-balls")} == {
        "friction", "ball_mass", "ball_diameter", "sheet_thickness", "sheet_modulus", "speed"}
    assert "grain_count" in {p.name for p in S.parameters_for("mujoco", "rice")}
    with pytest.raises(S.SensitivityError, match="does not read"):
        S.parameters_for("warp", "10-balls", ["contact_timeconst"])
    with pytest.raises(S.SensitivityError, match="mujoco, warp only"):
        S.parameters_for("pybullet", "10-balls")


def test_ranking_resume_and_outputs(tmp_path, monkeypatch):
    import xsim.scoop.rollout as rollout

    calls = []
    monkeypatch.setattr(rollout, "run_scoop", lambda b, scene, media=None: calls.append(scene) or _fake_result(scene))
    kw = dict(container="bowl-medium", media="10-balls", pours=2, parameters=["friction", "speed", "ball_mass"],
              out=tmp_path)
    doc = S.run_sensitivity("mujoco", **kw)
    assert len(calls) == doc["rollouts_planned"] == 2 * (1 + 6)
    ranked = [r["parameter"] for r in doc["rows"]]
    assert ranked == ["friction", "speed", "ball_mass"]  # friction moves the fake count by 3, speed by 1, mass by 0
    friction = doc["rows"][0]
    assert [c["delta"] for c in friction["cells"]] == [-2.0, 3.0]
    assert doc["base"]["seed"]["values"] == [5.0, 6.0]
    md = (tmp_path / "sensitivity-mujoco.md").read_text()
    assert "| 1 | friction (`balls.friction`)" in md and "contact_timeconst" not in md
    assert (tmp_path / "tornado-mujoco.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(S.SensitivityError, match="--resume"):
        S.run_sensitivity("mujoco", **kw)
    calls.clear()
    doc = S.run_sensitivity("mujoco", **{**kw, "pours": 3}, resume=True)  # one more pour: only its rollouts run
    assert len(calls) == 7 and {sc.balls.seed for sc in calls} == {2}
    state = json.loads((tmp_path / "rollouts-mujoco.json").read_text())
    assert len(state) == 21 and doc["rollouts_done"] == 21


def test_batch_gives_each_world_its_own_variant_and_pour(tmp_path, monkeypatch):
    import xsim.scoop.rollout as rollout

    batches, workers = [], []

    def batch(backend, scenes, observe_workers=1):
        batches.append(scenes)
        workers.append(observe_workers)
        return [_fake_result(sc) for sc in scenes]

    monkeypatch.setattr(rollout, "run_scoop_batch", batch)
    doc = S.run_sensitivity("warp", "bowl-medium", "10-balls", pours=2, parameters=["friction"], executor="batch",
                            batch_size=4, device="cpu", roll_device="cpu", workers=3, out=tmp_path)
    assert [len(b) for b in batches] == [4, 2] and workers == [3, 3]
    worlds = [(sc.balls.friction, sc.balls.seed) for b in batches for sc in b]
    assert sorted(worlds) == sorted((f, s) for f in (0.5, 0.3, 0.8) for s in (0, 1))
    assert all(sc.settings["warp"] == {"device": "cpu", "roll_device": "cpu"} for b in batches for sc in b)
    with pytest.raises(S.SensitivityError, match="workers"):
        S.run_sensitivity("warp", workers=2)  # helper processes belong to a batch
    assert doc["ignored"].keys() == {"contact_timeconst", "contact_dampratio"}
    with pytest.raises(S.SensitivityError, match="no batch"):
        S.run_sensitivity("mujoco", executor="batch")


@pytest.mark.slow
def test_warp_batch_on_cpu_runs_the_variants():
    """The real batch of worlds on the CPU: a base and a friction variant, one pour."""
    pytest.importorskip("warp")
    doc = S.run_sensitivity("warp", "bowl-medium", "10-balls", pours=1, parameters=["friction"], executor="batch",
                            device="cpu")
    cells = doc["rows"][0]["cells"]
    assert doc["rollouts_done"] == 3 and all(c["n"] == 1 for c in cells)
    assert doc["base"]["seed"]["mean"] is not None


def test_status_writes_the_table_from_what_is_done(tmp_path, monkeypatch):
    import xsim.scoop.rollout as rollout

    kw = dict(container="bowl-medium", media="10-balls", pours=2, parameters=["friction"], out=tmp_path)
    monkeypatch.setattr(rollout, "run_scoop", lambda b, scene, media=None: _fake_result(scene))
    S.run_sensitivity("mujoco", **{**kw, "pours": 1})
    monkeypatch.setattr(rollout, "run_scoop", lambda *a, **k: pytest.fail("--status runs nothing"))
    doc = S.run_sensitivity("mujoco", **kw, run=False, command="python -m xsim sensitivity --pours 2")
    assert doc["rollouts_done"] == 3 and doc["rollouts_left"] == 3
    md = (tmp_path / "sensitivity-mujoco.md").read_text()
    assert "3 left: `--resume` runs them" in md and "(1 pours)" in md and "`python -m xsim sensitivity --pours 2`" in md


def test_bad_batch_options_are_one_line_and_exit_code_2(tmp_path):
    cases = [(("--workers", "3"), "--workers 3: only with --executor batch"),
             (("--executor", "batch", "--workers", "0"), "--workers 0: at least 1"),
             (("--executor", "batch", "--roll-device", "cpu"), "--roll-device cpu: needs --device"),
             (("--executor", "batch", "--device", "cpu", "--roll-device", "gpu"), "--roll-device gpu: allowed")]
    for args, needle in cases:
        r = xsim("sensitivity", "--backend", "warp", *args, "--out", str(tmp_path / "s"))
        assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "s").exists()
