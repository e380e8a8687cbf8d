"""``xsim realgap`` (xsim.studies.realgap): each backend's 10-ball optimum over N pours of the
paper's three tasks, beside Table II. The bookkeeping is checked with a stand-in evaluator whose
counts depend on the pour seed, so means and standard deviations are known; no engine runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from xsim.optimize.evaluators import Evaluator
from xsim.optimize.objectives import Evaluation
from xsim.scoop.media import media_spec
from xsim.studies.realgap import TASKS, RealGapError, real_robot, run_realgap
from _harness import XSIM, xsim

THETA = [50.0, 10.0, 0.0, -0.015, 0.0]
OTHER = [60.0, 10.0, 0.0, -0.015, 5.0]


class SeededCounts(Evaluator):
    """scooped = (seed + offset) % n, offset 1 for Warp's runs and 0 for MuJoCo's; a through-sheet
    particle on seed 1 of 20 balls. Counts every rollout it is asked for."""

    name = "stand-in"

    def __init__(self):
        self.calls = 0

    def evaluate(self, objective, thetas):
        out = []
        for t in thetas:
            self.calls += 1
            n = media_spec(objective.media).count
            s = (objective.media_seed + (1 if objective.backend == "warp" else 0)) % n
            through = 1 if (objective.media == "20-balls" and objective.media_seed == 1) else 0
            out.append(Evaluation(theta=list(t), loss=-s / n, scooped=s, through_sheet=through, n_particles=n))
        return out


def test_the_real_robot_rows_are_table_ii_with_its_trials():
    r = real_robot("10-balls")
    assert r["mean"] == 7.9 and r["trials"] == [10, 7, 8, 8, 5, 9, 5, 9, 9, 9] and r["unit"] == "balls"
    assert real_robot("rice")["mean"] == 48.25 and real_robot("rice")["unit"] == "g"
    assert np.isclose(np.mean(real_robot("20-balls")["trials"]), real_robot("20-balls")["mean"])


def test_means_stds_and_gaps_over_the_pours_with_mujocos_optimum_run_everywhere(tmp_path):
    ev = SeededCounts()
    doc = run_realgap(["mujoco", "warp"], seeds=4, optima={"mujoco": THETA, "warp": OTHER}, evaluator=ev,
                      out=tmp_path)
    pairs = {(r["optimised_on"], r["run_on"]) for r in doc["rows"]}
    assert pairs == {("mujoco", "mujoco"), ("warp", "warp"), ("mujoco", "warp")}
    assert ev.calls == 3 * len(TASKS) * 4
    row = next(r for r in doc["rows"] if (r["optimised_on"], r["run_on"], r["task"]) == ("warp", "warp", "10-balls"))
    assert row["values"] == [1, 2, 3, 4] and row["mean"] == 2.5
    assert row["std"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1)) and row["gap"] == pytest.approx(2.5 - 7.9)
    rice = next(r for r in doc["rows"] if (r["run_on"], r["task"]) == ("mujoco", "rice"))
    grain_g = 1e3 * media_spec("rice").mass
    assert rice["values"] == pytest.approx([0, grain_g, 2 * grain_g, 3 * grain_g]) and rice["unit"] == "g"
    assert next(r for r in doc["rows"] if r["task"] == "20-balls")["flagged"] == [1]
    md = (tmp_path / "realgap.md").read_text()
    assert "| warp | warp | 10-balls | 2.50 +- 1.29 balls | 7.9 | -5.40 |" in md
    assert (tmp_path / "realgap.png").read_bytes()[:4] == b"\x89PNG"
    # resumed: every trial is in replays.json, none runs again
    again = SeededCounts()
    assert run_realgap(["mujoco", "warp"], seeds=4, optima={"mujoco": THETA, "warp": OTHER}, evaluator=again,
                       out=tmp_path, resume=True)["rows"] == doc["rows"]
    assert again.calls == 0


class LosesWarpSeed2(SeededCounts):
    """SeededCounts, except that Warp's rollouts of pour 2 raise (a device lost mid-study)."""

    def evaluate(self, objective, thetas):
        if objective.backend == "warp" and objective.media_seed == 2:
            from xsim.optimize.objectives import raised_evaluation

            return [raised_evaluation(t, RuntimeError("CUDA error 999: unknown error")) for t in thetas]
        return super().evaluate(objective, thetas)


def test_a_trial_that_raised_is_not_counted_and_the_resume_runs_only_it(tmp_path):
    from xsim.optimize.objectives import RolloutsRaised

    optima = {"mujoco": THETA, "warp": OTHER}
    with pytest.raises(RolloutsRaised, match=r"realgap trials: .* raised and are not counted.*CUDA error 999"):
        run_realgap(["mujoco", "warp"], seeds=4, optima=optima, evaluator=LosesWarpSeed2(), out=tmp_path)
    kept = json.loads((tmp_path / "replays.json").read_text())
    assert kept and not [k for k in kept if "warp|" in k and k.endswith("|2")]
    again = SeededCounts()
    doc = run_realgap(["mujoco", "warp"], seeds=4, optima=optima, evaluator=again, out=tmp_path, resume=True)
    assert again.calls == 3 * len(TASKS) * 4 - len(kept)  # the study stopped at the trial that raised
    assert doc["rows"] == run_realgap(["mujoco", "warp"], seeds=4, optima=optima, evaluator=SeededCounts())["rows"]


def test_two_optima_that_are_one_trajectory_share_each_trial(tmp_path):
    ev = SeededCounts()
    doc = run_realgap(["mujoco", "warp"], seeds=3, optima={"mujoco": THETA, "warp": THETA}, evaluator=ev,
                      out=tmp_path)
    assert ev.calls == 2 * len(TASKS) * 3  # warp->warp and mujoco->warp are one rollout each
    rows = {(r["optimised_on"], r["run_on"], r["task"]): r["values"] for r in doc["rows"]}
    assert rows[("warp", "warp", "20-balls")] == rows[("mujoco", "warp", "20-balls")] == [1, 2, 3]
    assert doc["optima"]["warp"]["same_trajectory_as"] == ["mujoco"]
    md = (tmp_path / "realgap.md").read_text()
    assert md.count("optima are the same trajectory") == 1 and "mujoco's and warp's optima are the same " \
        "trajectory: on warp their rows are the same rollouts" in md, md
    # a study that ran MuJoCo's optimum everywhere before Warp's optimum was known: Warp's rows come for free
    replays = json.loads((tmp_path / "replays.json").read_text())
    (tmp_path / "replays.json").write_text(json.dumps({k: v for k, v in replays.items() if not k.startswith("warp->")}))
    again = SeededCounts()
    assert run_realgap(["mujoco", "warp"], seeds=3, optima={"mujoco": THETA, "warp": THETA}, evaluator=again,
                       out=tmp_path, resume=True)["rows"] == doc["rows"]
    assert again.calls == 0


def test_a_study_killed_mid_way_resumes_without_rerunning_its_trials(tmp_path):
    args = ["realgap", "--objective", "analytic", "--backends", "mujoco,warp", "--seeds", "6", "--popsize", "3",
            "--generations", "2", "--executor", "serial"]
    out = tmp_path / "s"
    proc = subprocess.Popen([*XSIM, *args, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    replays = out / "replays.json"
    deadline = time.time() + 60
    while not replays.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = json.loads(replays.read_text()) if replays.exists() else {}
    r = xsim(*args, "--out", str(out), "--resume")
    assert r.returncode == 0, r.stderr
    after = json.loads(replays.read_text())
    assert len(after) == 3 * len(TASKS) * 6 and all(after[k] == v for k, v in before.items())
    fresh = xsim(*args, "--out", str(tmp_path / "fresh"))
    assert fresh.returncode == 0, fresh.stderr
    assert json.loads((tmp_path / "fresh" / "realgap.json").read_text())["rows"] == \
        json.loads((out / "realgap.json").read_text())["rows"]


def test_an_optimum_from_a_run_folder_is_used_instead_of_optimising(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    names = ["k1", "k2", "a1", "b1", "dangle_deg"]
    (run / "result.json").write_text(json.dumps({"best_theta": dict(zip(names, THETA))}))
    r = xsim("realgap", "--objective", "analytic", "--backends", "mujoco", "--seeds", "2", "--executor", "serial",
             "--optimum", f"mujoco={run}", "--out", str(tmp_path / "s"))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "s" / "realgap.json").read_text())
    assert doc["optima"]["mujoco"] == {"theta": THETA, "source": "given"}
    assert not (tmp_path / "s" / "optimise-mujoco").exists()


@pytest.mark.parametrize("args, message", [
    (["--seeds", "1"], "--seeds 1: at least 2"),
    (["--task", "soup"], "--task soup: allowed 10-balls, 20-balls, rice"),
    (["--optimum", "mujoco"], "--optimum 'mujoco': expected BACKEND=RUN_FOLDER"),
    (["--optimum", "mujoco=/nonexistent"], "cannot read a best_theta from /nonexistent"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    r = xsim("realgap", "--objective", "analytic", "--backends", "mujoco", "--executor", "serial", *args,
             "--out", str(tmp_path / "s"))
    assert r.returncode == 2 and message in r.stderr + r.stdout, r.stderr
    assert "Traceback" not in r.stderr


def test_too_few_seeds_are_refused_by_the_study_too():
    with pytest.raises(RealGapError, match="at least 2"):
        run_realgap(["mujoco"], seeds=1, optima={"mujoco": THETA}, evaluator=SeededCounts())
