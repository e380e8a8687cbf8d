"""xsim select: the recommendation follows the weights, the tolerances and the task's effects.

Synthetic result documents (no simulation): MuJoCo accurate but slow, Warp fast but less
accurate, PyBullet collapsed under gravity.
"""

from __future__ import annotations

import json

import pytest

from xsim.cli import main
from xsim.studies.select import select_backend


def _run(name, half_err, rim_err, oor, wall, stable=True, settled=True):
    ideal = {"half_angle_deg": 56.44, "rim_diameter_mm": 83.33, "depth_mm": 27.64}
    return {
        "backend": name, "half_angle_deg": ideal["half_angle_deg"] + half_err,
        "rim_diameter_mm": ideal["rim_diameter_mm"] + rim_err, "depth_mm": 27.6, "out_of_round_mm": oor,
        "apex_offset_mm": 0.1, "wall_s": wall, "sim_s": 1.7, "steps": 1000, "stable": stable, "settled": settled,
        "half_angle_drift_deg_per_s": 0.01, "settings": {"dt": 0.001}, "deviations": [], "version": "x",
        "error_vs_ideal": {"half_angle_deg": half_err, "rim_diameter_mm": rim_err, "depth_mm": 0.0},
        "error_vs_reference": {"half_angle_deg": half_err, "rim_diameter_mm": rim_err, "depth_mm": 0.0},
    }


def validate_doc(roll=60.0):
    return {
        "roll_deg": roll,
        "ideal": {"half_angle_deg": 56.44, "rim_diameter_mm": 83.33, "depth_mm": 27.64},
        "reference": {"file": "deformation.toml", "source": "derived"},
        "backends": {
            "mujoco": _run("mujoco", 0.1, 0.1, 0.5, 30.0),
            "warp": _run("warp", 0.8, 1.2, 1.5, 3.0),
            "pybullet": _run("pybullet", -38.0, -53.0, 21.0, 14.0),
        },
        "pairwise": [],
    }


def stability_doc():
    cells = {}
    for b, fails in (("mujoco", 0), ("warp", 1), ("pybullet", 2)):
        for i in range(6):
            status = "blow-up" if i < fails else "ok"
            cells[f"c{i}|{b}"] = {"case": f"c{i}", "backend": b, "status": status}
    return {"kind": "stability", "cells": cells, "cases": {}}


def test_select_changes_choice_when_weight_moves_from_accuracy_to_speed():
    docs = [validate_doc(), stability_doc()]
    accurate = select_backend(docs, accuracy_weight=1.0, speed_weight=0.0, stability_weight=0.0)
    fast = select_backend(docs, accuracy_weight=0.0, speed_weight=1.0, stability_weight=0.0)
    assert accurate["choice"] == "mujoco"
    assert fast["choice"] == "warp"
    # and the switch happens somewhere in between, monotonically
    choices = [select_backend(docs, accuracy_weight=1 - w, speed_weight=w, stability_weight=0.0)["choice"]
               for w in (0.0, 0.25, 0.5, 0.75, 1.0)]
    assert choices[0] == "mujoco" and choices[-1] == "warp"
    switch = choices.index("warp")
    assert all(c == "mujoco" for c in choices[:switch]) and all(c == "warp" for c in choices[switch:])


def test_backend_outside_tolerance_ranks_below_those_within_even_when_it_is_fast():
    doc = validate_doc()
    doc["backends"]["pybullet"]["wall_s"] = 0.5  # fastest of all, but a collapsed cone
    out = select_backend([doc], accuracy_weight=0.0, speed_weight=1.0)
    assert out["choice"] != "pybullet"
    pb = next(r for r in out["ranking"] if r["backend"] == "pybullet")
    assert not pb["within_tolerance"]
    assert out["ranking"][-1]["backend"] == "pybullet"
    relaxed = select_backend([doc], accuracy_weight=0.0, speed_weight=1.0, require_tolerance=False)
    assert relaxed["choice"] == "pybullet"


def test_a_task_needing_container_contact_excludes_backends_that_cannot_do_it():
    from xsim.studies.select import TASK_EFFECTS

    caps = {"mujoco": set(TASK_EFFECTS["scoop"]), "pybullet": set(TASK_EFFECTS["cup"]),
            "warp": set(TASK_EFFECTS["cup"])}
    out = select_backend([validate_doc()], task="scoop", accuracy_weight=0.0, speed_weight=1.0, capabilities=caps)
    assert out["choice"] == "mujoco"
    warp = next(r for r in out["ranking"] if r["backend"] == "warp")
    assert not warp["eligible"] and any("container_contact" in x for x in warp["reasons"])


def test_stability_failures_count_against_a_backend():
    out = select_backend([validate_doc(), stability_doc()], accuracy_weight=0.0, speed_weight=0.0,
                         stability_weight=1.0)
    by = {r["backend"]: r for r in out["ranking"]}
    assert by["mujoco"]["stability"] == 1.0
    assert by["warp"]["stability"] == pytest.approx(5 / 6)
    assert out["choice"] == "mujoco"


def test_select_cli_writes_machine_readable_choice(tmp_path, capsys):
    v = tmp_path / "v.json"
    v.write_text(json.dumps(validate_doc()))
    out = tmp_path / "choice.json"
    main(["select", str(v), "--accuracy-weight", "0", "--speed-weight", "1", "--json", str(out)])
    doc = json.loads(out.read_text())
    assert doc["choice"] == "warp"
    assert {"choice", "ranking", "weights", "tolerances", "task"} <= set(doc)
    assert "choice: warp" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["no_such.json"], ["{v}", "--roll", "130"], ["{v}", "--task", "juggle"],
                                  ["{v}", "--needs", "telepathy"], ["{v}", "--speed-weight", "-1"]])
def test_select_bad_input_is_one_line_exit_2(tmp_path, capsys, args):
    v = tmp_path / "v.json"
    v.write_text(json.dumps(validate_doc()))
    with pytest.raises(SystemExit) as e:
        main(["select"] + [a.format(v=v) for a in args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("xsim: error:") and "\n" not in err and "Traceback" not in err
