"""Claims about the MuJoCo flex backend's internals (the shared claims are the contract,
tests/backends): the validate document, and what its model holds for each scene."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("mujoco")

from xsim.backends.mujoco import MujocoBackend  # noqa: E402
from xsim.scene import cup_scene, roll_scene  # noqa: E402


def test_validate_roll_60_meets_the_foundation_tolerances_in_60_s(tmp_path):
    out = tmp_path / "out.json"
    proc = subprocess.run(
        [sys.executable, "-m", "xsim", "validate", "--roll", "60", "--backend", "mujoco", "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert set(doc) >= {"roll_deg", "ideal", "reference", "backends", "pairwise"}
    r = doc["backends"]["mujoco"]
    for key in ("half_angle_deg", "rim_diameter_mm", "depth_mm", "out_of_round_mm", "apex_offset_mm", "wall_s",
                "sim_s", "steps", "stable", "settled", "half_angle_drift_deg_per_s", "settings", "deviations", "sheet"):
        assert key in r, key
    assert abs(r["half_angle_deg"] - 56.44) <= 1.0
    assert abs(r["rim_diameter_mm"] - 83.3) <= 2.0
    assert r["out_of_round_mm"] <= 2.0
    assert r["stable"]  # settled: a contract claim (tests/backends), a measured MuJoCo limit
    assert r["wall_s"] <= 60.0
    assert r["settings"]["dt"] == MujocoBackend.default_settings()["dt"]
    assert len(r["sheet"]["vertices"]) == 293 and len(r["sheet"]["faces"]) == 504
    assert doc["reference"]["source"] == "derived from the developable-cone model"


def test_roll_scene_builds_no_contact_geometry():
    m = MujocoBackend.build(roll_scene(60)).model
    assert m.ngeom == 0  # no proxies, no table, no balls
    assert m.flex_contype[0] == 0 and m.flex_conaffinity[0] == 0
    assert m.nbody == 1 + 1 + 293  # world, hand, one body per sheet vertex


def test_cup_scene_builds_balls_but_no_table_or_proxies():
    m = MujocoBackend.build(cup_scene()).model
    assert m.ngeom == 10
    assert m.flex_contype[0] == 1


