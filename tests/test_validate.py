"""Claims about ``xsim validate``'s document: the model's own answer is the first row and every
other row carries its error against it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from xsim.backends.base import BackendUnavailable, get_backend
from xsim.scene import roll_scene
from xsim.studies.validate import validate

# A small sheet (2 rings x 24 rim steps): the static minimum takes seconds instead of minutes.
SMALL = {"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24}


def test_the_model_row_comes_first_and_others_carry_their_error_against_it(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    try:
        get_backend("warp")
    except BackendUnavailable as err:
        pytest.skip(str(err))
    doc = validate(roll_scene(60).with_updates(**SMALL), ["warp", "static"])
    names = list(doc["backends"])
    assert names == ["static", "warp"]
    model, warp = doc["backends"]["static"], doc["backends"]["warp"]
    assert model["stable"] and model["settled"] and "error_vs_model" not in model
    err = warp["error_vs_model"]
    assert err["backend"] == "static"
    assert err["half_angle_deg"] == pytest.approx(warp["half_angle_deg"] - model["half_angle_deg"])
    assert err["out_of_round_mm"] == pytest.approx(warp["out_of_round_mm"] - model["out_of_round_mm"])
    assert err["axis_tilt_deg"] == pytest.approx(warp["axis_tilt_deg"] - model["axis_tilt_deg"])
    assert 0.0 <= err["chamfer_aligned_mm"] < 5.0


def test_without_the_model_no_row_claims_an_error_against_it():
    try:
        get_backend("warp")
    except BackendUnavailable as err:
        pytest.skip(str(err))
    doc = validate(roll_scene(60).with_updates(**SMALL), ["warp"])
    assert "error_vs_model" not in doc["backends"]["warp"]


def test_validate_from_the_shell_writes_the_document_with_every_key(tmp_path):
    """The main job end to end through the shell, on the model's own backend (about a second of
    solving; the engines' rolls are contract claims, tests/backends)."""
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, "-m", "xsim", "validate", "--roll", "60", "--backend", "static",
                           "--json", str(out)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")})
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert set(doc) >= {"roll_deg", "ideal", "reference", "backends", "pairwise"}
    r = doc["backends"]["static"]
    for key in ("half_angle_deg", "rim_diameter_mm", "depth_mm", "out_of_round_mm", "apex_offset_mm", "wall_s",
                "sim_s", "steps", "stable", "settled", "half_angle_drift_deg_per_s", "axis_tilt_deg", "settings",
                "deviations", "sheet", "verdict"):
        assert key in r, key
    assert abs(r["half_angle_deg"] - doc["ideal"]["half_angle_deg"]) <= 1.0
    assert abs(r["rim_diameter_mm"] - doc["ideal"]["rim_diameter_mm"]) <= 2.0
    assert r["stable"] and r["settled"]
    assert len(r["sheet"]["vertices"]) == 293 and len(r["sheet"]["faces"]) == 504
    assert doc["reference"]["source"] == "derived from the developable-cone model"


def test_gripped_the_models_cone_is_the_developable_cone_and_hangs_straight(tmp_path):
    """The roll scene holds ring 1 and the roller-pinched seam as the real hand's mount does (the
    default, also ``--grip``): the model's equilibrium is then the developable cone (measured:
    56.45 deg against 56.44, 0.09 mm out of round, tilt 0.02 deg at roll 60), where held by the
    apex alone (``--hang``) it hangs 13 deg tilted."""
    docs = {}
    for flag in (["--hang"], []):
        out = tmp_path / f"out{len(flag)}.json"
        proc = subprocess.run([sys.executable, "-m", "xsim", "validate", "--roll", "60", "--backend", "static",
                               *flag, "--json", str(out)], capture_output=True, text=True, timeout=300,
                              env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")})
        assert proc.returncode == 0, proc.stderr
        docs[bool(flag)] = json.loads(out.read_text())
    hung, gripped = docs[True]["backends"]["static"], docs[False]["backends"]["static"]
    ideal = docs[False]["ideal"]
    assert abs(gripped["half_angle_deg"] - ideal["half_angle_deg"]) <= 0.1
    assert abs(gripped["rim_diameter_mm"] - ideal["rim_diameter_mm"]) <= 0.2
    assert gripped["out_of_round_mm"] <= 0.2 and gripped["axis_tilt_deg"] <= 0.5
    assert hung["axis_tilt_deg"] >= 5.0 and hung["out_of_round_mm"] >= 1.0
