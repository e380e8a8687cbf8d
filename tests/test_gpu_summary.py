"""benchmarks/gpu_summary.py: what the GPU calls' raw outputs become in reports/gpu/summary.json."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("gpu_summary", ROOT / "benchmarks" / "gpu_summary.py")
gpu_summary = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_summary)


def _call(tmp: Path, name: str, card: str, files: dict) -> Path:
    folder = tmp / name
    folder.mkdir()
    (folder / "card.txt").write_text(f"name, driver_version\n{card}, 580\n")
    for file, data in files.items():
        (folder / file).write_text(json.dumps(data))
    return folder


def _cloth(figures: dict, state: str = "global") -> dict:
    return {"rows": [{"worlds": n, "world_state": state, "world_substeps_per_s": v} for n, v in figures.items()]}


def test_figures_of_one_card_merge_over_calls_and_another_card_replaces_them(tmp_path):
    a = _call(tmp_path, "a", "H100", {"cloth-one-launch-float64.json": _cloth({1: 10.0, 1024: 100.0})})
    b = _call(tmp_path, "b", "H100", {"cloth-one-launch-float64.json": _cloth({1024: 200.0})})
    c = _call(tmp_path, "c", "H200", {"cloth-one-launch-float64.json": _cloth({8192: 300.0})})
    same = gpu_summary.summarise([a, b])["warp_world_substeps_per_s"]
    assert same["float64"] == {"1": 10.0, "1024": 200.0} and same["card"] == "H100" and same["sources"] == ["a", "b"]
    other = gpu_summary.summarise([a, b, c])
    assert other["warp_world_substeps_per_s"]["float64"] == {"8192": 300.0}
    assert other["card"] == "H200" and other["cards"] == {"a": "H100", "b": "H100", "c": "H200"}


def test_mjwarps_figures_carry_our_solvers_of_the_same_call_not_a_later_one(tmp_path):
    mj = {"rows": [{"scene": "roll60", "worlds": 1024, "world_steps_per_s": 5.0}]}
    a = _call(tmp_path, "a", "H100", {"mjwarp.json": mj, "cloth-one-launch-float32.json": _cloth({1024: 50.0})})
    b = _call(tmp_path, "b", "H100", {"cloth-one-launch-float32.json": _cloth({1024: 80.0})})
    out = gpu_summary.summarise([a, b])
    assert out["warp_world_substeps_per_s"]["float32"]["1024"] == 80.0
    same = out["mjwarp_world_steps_per_s"]["warp_same_call"]["roll60_float32_world_substeps_per_s"]
    assert same == {"1024": 50.0}


def test_the_control_step_is_the_default_world_states_and_both_are_kept_apart(tmp_path):
    rows = [{"step_kernel": "one-launch", "world_state": st, "observe": "device", "worlds": 240, "observe_workers": 0,
             "wall_s_per_control_step": t, "engine_step_s_per_control_step": t, "observe_s_per_control_step": 0.0}
            for st, t in (("global", 0.020), ("shared", 0.030))]  # shared last: a summary that took every row would read it
    out = gpu_summary.summarise([_call(tmp_path, "a", "H100", {"scoop-control-step.json": rows})])
    assert out["scoop_control_step_ms"]["240"] == 20.0
    assert out["scoop_control_step_ms_by_world_state"]["shared"] == {"240": 30.0}


def test_rows_of_the_one_step_without_step_kernel_or_world_state_count_as_one_launch_global(tmp_path):
    cloth = {"rows": [{"worlds": 1024, "world_substeps_per_s": 100.0, "bandwidth_fraction": 0.1}]}
    scoop = [{"observe": "device", "worlds": 240, "observe_workers": 0, "wall_s_per_control_step": 0.020,
              "engine_step_s_per_control_step": 0.019, "observe_s_per_control_step": 0.001}]
    out = gpu_summary.summarise([_call(tmp_path, "a", "H100", {"cloth-one-launch-float32.json": cloth,
                                                              "scoop-control-step.json": scoop})])
    assert out["warp_world_substeps_per_s"]["float32"] == {"1024": 100.0}
    assert out["warp_bandwidth_fraction"]["float32"] == {"1024": 0.1}
    assert out["scoop_control_step_ms"]["240"] == 20.0
    assert "warp_world_substeps_per_s_by_world_state" not in out and "scoop_control_step_ms_by_world_state" not in out


def test_console_lines_with_and_without_a_step_kernel_are_read(tmp_path):
    lines = ["one-launch    12 worlds, device observation,  0 observers:    10.00 ms per control step (engine 9.00, observe 1.00)",
             "  240 worlds, device observation,  0 observers:    20.00 ms per control step (engine 19.00, observe 1.00)",
             "  240 worlds without bending, device observation,  0 observers:    5.00 ms per control step (engine 4.00, observe 1.00)"]
    folder = _call(tmp_path, "a", "H100", {})
    (folder / "measure-output.txt").write_text("\n".join(lines) + "\n")
    out = gpu_summary.summarise([folder])
    assert out["scoop_control_step_ms"]["240"] == 20.0 and "12" not in out["scoop_control_step_ms"]  # 12: first in its call
