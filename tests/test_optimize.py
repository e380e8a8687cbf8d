"""Claims about the CMA-ES optimiser: it stays in the paper's bounds, survives blow-ups, resumes
after kill -9 to the same result, gives the same result on every executor, and its ablation and
transfer commands write their tables; bad input is one line and exit code 2.

The mechanism tests score candidates with ``AnalyticObjective`` (a cheap deterministic stand-in
for the rollout, injected through the evaluator interface or the CLI's hidden ``--objective
analytic``); one slow test runs real MuJoCo rollouts.
"""

import json
import re

import numpy as np
import pytest

from xsim.optimize.evaluators import BatchEvaluator, ProcessPoolEvaluator, SerialEvaluator
from xsim.optimize.objectives import AnalyticObjective, Evaluation, RolloutsRaised, penalty_loss
from xsim.optimize.cmaes import optimize
from xsim.optimize.problem import Budget, OptimizeError, Problem
from xsim.scoop.trajectory import THETA_NAMES
from _harness import kill_9_mid_optimize, xsim

PROBLEM = Problem("mujoco", "bowl-medium", "10-balls", objective="analytic")
SMALL = Budget(popsize=6, generations=6, seed=3)


@pytest.fixture(scope="module")
def serial_result():
    return optimize(PROBLEM, SMALL, SerialEvaluator())


def test_every_candidate_lies_inside_the_papers_bounds_with_open_ends_open(serial_result):
    b = PROBLEM.bounds()
    thetas = [e["theta"] for h in serial_result.history for e in h["evaluations"]]
    assert len(thetas) == SMALL.popsize * SMALL.generations
    assert all(b.contains(t) for t in thetas)
    # the unit box's corners map onto the paper's ends; an open end is never reached
    low, high = PROBLEM.theta_of(np.zeros(5)), PROBLEM.theta_of(np.ones(5))
    assert low[0] > b.lower[0] and low[3] > b.lower[3] and low[2] == b.lower[2]  # k1, b1 open below; a1 closed
    assert np.allclose(high, b.upper)


def test_cma_es_beats_the_seed_and_nears_the_stand_ins_optimum():
    r = optimize(PROBLEM, Budget(popsize=8, generations=15, seed=0), SerialEvaluator())
    assert r.best_loss < r.seed_evaluation["loss"]
    assert r.best_loss < -0.8  # the stand-in's optimum is -1
    assert [h["best_so_far_loss"] for h in r.history] == sorted((h["best_so_far_loss"] for h in r.history),
                                                                 reverse=True)
    assert r.trajectory["theta"] == dict(zip(THETA_NAMES, r.best["theta"]))


class _Raises:
    """An objective whose every other candidate raises: an engine error is a result."""

    penalty = 3.0

    def __init__(self):
        self.calls = 0

    def __call__(self, theta):
        self.calls += 1
        if self.calls % 2:
            raise RuntimeError("solver exploded")
        return Evaluation(theta=list(theta), loss=0.0, raw_loss=0.0)


class _FloorAt:
    """Scores -1 (the floor) for candidates whose first box coordinate x exceeds ``x0``, else -slope x."""

    penalty = 3.0
    floor = -1.0

    def __init__(self, x0, slope=0.5):
        self.x0, self.slope, self.lower, self.upper = x0, slope, PROBLEM.bounds().lower, PROBLEM.bounds().upper

    def __call__(self, theta):
        x = (theta[0] - self.lower[0]) / (self.upper[0] - self.lower[0])
        loss = -1.0 if x > self.x0 else -self.slope * x
        return Evaluation(theta=list(theta), loss=loss, raw_loss=loss)


def test_a_run_stops_in_the_generation_that_reaches_the_losss_floor():
    # half the first generation lies above the box centre: the floor is hit at once
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), objective=_FloorAt(0.5), evaluate_seed=False)
    assert r.generations_done == 1 and "ftarget" in r.stop and r.best_loss == -1.0
    # out of reach (x > 2 never happens in the unit box): the whole budget runs
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), objective=_FloorAt(2.0), evaluate_seed=False)
    assert r.generations_done == SMALL.generations and "ftarget" not in r.stop


def test_a_flat_loss_does_not_end_the_search_it_runs_the_budget_and_moves():
    # nothing scooped anywhere (every loss 0, as in a small bowl at the seed): the paper's budget runs
    # and the strategy keeps sampling new candidates rather than stopping on the flat generation
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), objective=_FloorAt(2.0, slope=0.0), evaluate_seed=False)
    assert r.generations_done == SMALL.generations and not set(r.stop) - {"generations", "maxiter"}
    xs = [tuple(x) for h in r.history for x in h["x"]]
    assert len(set(xs)) == len(xs)


def test_blow_ups_non_finite_losses_and_errors_are_penalised_and_counted_never_fatal():
    b = PROBLEM.bounds()
    blows = AnalyticObjective("mujoco", tuple(b.lower), tuple(b.upper), blowup_above=0.5)
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), objective=blows, evaluate_seed=False)
    evs = [e for h in r.history for e in h["evaluations"]]
    pen = [e for e in evs if e["penalised"]]
    assert pen and r.penalised == len(pen) == sum(h["penalised"] for h in r.history)
    assert all(e["loss"] == penalty_loss() and "blow-up" in e["failure"] for e in pen)
    assert not r.best["penalised"]
    r2 = optimize(PROBLEM, Budget(popsize=4, generations=2, seed=0), SerialEvaluator(), objective=_Raises(),
                  evaluate_seed=False)
    assert r2.penalised == 4 and all("solver exploded" in e["failure"] for h in r2.history for e in h["evaluations"]
                                     if e["penalised"])


class _DeviceLost:
    """The stand-in's scores until ``after`` candidates, then every rollout raises (a device lost)."""

    penalty = 3.0

    def __init__(self, after):
        self.after, self.calls = after, 0
        b = PROBLEM.bounds()
        self.inner = AnalyticObjective("mujoco", tuple(b.lower), tuple(b.upper))

    def __call__(self, theta):
        self.calls += 1
        if self.calls > self.after:
            raise RuntimeError("CUDA error 999: unknown error")
        return self.inner(theta)


def test_a_generation_whose_every_rollout_raised_stops_the_run_at_its_checkpoint_and_resume_goes_on(tmp_path):
    budget = Budget(popsize=4, generations=3, seed=0)
    whole = optimize(PROBLEM, budget, SerialEvaluator(), objective=_DeviceLost(10**9), evaluate_seed=False)
    with pytest.raises(RolloutsRaised, match=r"generation 2: every one of its 4 rollouts raised .*CUDA error 999.*"
                                             r"checkpoint stays at generation 1"):
        optimize(PROBLEM, budget, SerialEvaluator(), tmp_path, objective=_DeviceLost(4), evaluate_seed=False)
    checkpoint = json.loads((tmp_path / "checkpoint.json").read_text())
    assert len(checkpoint["history"]) == 1 and not (tmp_path / "result.json").exists()
    resumed = optimize(PROBLEM, budget, SerialEvaluator(), tmp_path, resume=True, objective=_DeviceLost(10**9),
                       evaluate_seed=False)
    assert resumed.penalised == whole.penalised and resumed.best_loss == whole.best_loss
    assert [h["x"] for h in resumed.history] == [h["x"] for h in whole.history]


def test_an_ablation_row_holds_its_parameter_at_the_seed_value():
    p = Problem("mujoco", "bowl-medium", "10-balls", fixed=("k2", "dangle_deg"), objective="analytic")
    r = optimize(p, Budget(popsize=4, generations=2, seed=0), SerialEvaluator(), evaluate_seed=False)
    seed = p.seed_theta()
    for h in r.history:
        assert len(h["x"][0]) == 3
        for e in h["evaluations"]:
            assert e["theta"][1] == seed[1] and e["theta"][4] == 0.0


def test_process_pool_and_batch_give_the_serial_result_for_the_same_seed(serial_result):
    with ProcessPoolEvaluator(max_workers=2) as pool:
        pooled = optimize(PROBLEM, SMALL, pool)
    batched = optimize(PROBLEM, SMALL, BatchEvaluator())
    assert pooled.best_theta == serial_result.best_theta == batched.best_theta
    assert [h["x"] for h in pooled.history] == [h["x"] for h in serial_result.history]


def test_ray_executor_and_process_pool_give_the_same_result_for_the_same_seed(serial_result):
    pytest.importorskip("ray", reason="the optional 'ray' extra is not installed (pip install 'xsim[ray]')")
    import ray

    from xsim.optimize.evaluators import RayEvaluator

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r = optimize(PROBLEM, SMALL, RayEvaluator())
    finally:
        ray.shutdown()
    with ProcessPoolEvaluator(max_workers=2) as pool:
        pooled = optimize(PROBLEM, SMALL, pool)
    assert r.best_theta == pooled.best_theta == serial_result.best_theta
    assert r.executor["executor"] == "ray"


def test_kill_9_mid_run_then_resume_ends_with_the_uninterrupted_best(tmp_path):
    args = ["optimize", "--objective", "analytic", "--analytic-delay", "0.05", "--popsize", "5", "--generations", "8",
            "--seed", "11", "--executor", "serial"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    kill_9_mid_optimize(args, killed)
    assert xsim(*args, "--out", str(killed), "--resume").returncode == 0
    assert xsim(*args, "--out", str(whole)).returncode == 0
    a, b = (json.loads((d / "result.json").read_text()) for d in (killed, whole))
    assert a["best_theta"] == b["best_theta"] and a["best_loss"] == b["best_loss"]
    assert a["generations_done"] == b["generations_done"] == 8
    assert [h["x"] for h in a["history"]] == [h["x"] for h in b["history"]]
    assert (killed / "convergence.png").stat().st_size > 0
    assert sorted(p.suffix for p in killed.iterdir()) == [".json", ".json", ".json", ".md", ".png"]  # no pickle


@pytest.mark.parametrize("edit, replays", [(1e-6, False), (1e-13, True)])
def test_resume_refuses_a_checkpoint_whose_candidates_do_not_replay(tmp_path, edit, replays):
    """One coordinate of one candidate moved by 1e-6 of the unit box (an edited file) does not
    replay; by 1e-13 (another platform's linear algebra, ~1e-14 measured) it does."""
    optimize(PROBLEM, Budget(popsize=4, generations=2, seed=0), out=tmp_path)
    path = tmp_path / "checkpoint.json"
    ck = json.loads(path.read_text())
    ck["history"][1]["x"][0][0] += edit
    path.write_text(json.dumps(ck))
    if replays:
        r = optimize(PROBLEM, Budget(popsize=4, generations=3, seed=0), out=tmp_path, resume=True)
        assert r.generations_done == 3
        return
    with pytest.raises(OptimizeError, match="generation 2 does not replay"):
        optimize(PROBLEM, Budget(popsize=4, generations=3, seed=0), out=tmp_path, resume=True)


def test_ablate_writes_table_i_with_the_papers_numbers_beside_ours(tmp_path):
    r = xsim("ablate", "--objective", "analytic", "--popsize", "3", "--generations", "2", "--executor", "serial",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "ablation.json").read_text())
    assert doc["rows"] == ["Initialization", "No k1", "No k2", "No a1", "No b1", "No dangle", "Full"]
    assert doc["columns"] == ["big", "medium", "small"]
    assert doc["paper"]["Full"] == {"big": 10, "medium": 10, "small": 9}
    assert all(isinstance(doc["cells"][row][c]["scooped"], int) for row in doc["rows"] for c in doc["columns"])
    md = (tmp_path / "ablation.md").read_text()
    assert "| No k1 |" in md and "(2)" in md  # the paper's "No k1, big" is 2
    # the ordering sentence per column, from the counts; the paper's Full is its column's best
    for c in doc["columns"]:
        full = doc["cells"]["Full"][c]["scooped"]
        beat = [r for r in doc["rows"] if r != "Full" and doc["cells"][r][c]["scooped"] > full]
        line = next(x for x in md.splitlines() if x.startswith(f"- {c}: Full {full} >= "))
        assert (line.split(": ")[2].startswith("holds") if not beat else f"broken by {beat[0]}" in line), line
        assert line.endswith("in the paper it holds on these rows"), line


def test_an_ablation_share_runs_only_its_cells_and_the_whole_run_reuses_them(tmp_path):
    common = ("--objective", "analytic", "--popsize", "3", "--generations", "2", "--executor", "serial",
              "--out", str(tmp_path))
    r = xsim("ablate", *common, "--cell", "big:No k1", "--cell", "small:Full")
    assert r.returncode == 0, r.stderr
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob("*/*/manifest.json")) == [
        "bowl-big/no-k1/manifest.json", "bowl-small/full/manifest.json"]
    assert not (tmp_path / "ablation.json").exists()  # a share never stands for the whole table
    progress = json.loads((tmp_path / "ablation-progress.json").read_text())["cells"]
    assert progress["No k1"]["big"]["state"] == "done" and progress["No k1"]["big"]["generations"] == 2
    assert progress["Initialization"]["small"]["state"] == "done"  # the Full run's seed
    assert progress["No b1"]["medium"] == {"state": "not started"}
    # a share killed after its first generation reads as checkpointed at generation 1
    from xsim.studies.ablation import write_ablation_progress

    ck = tmp_path / "bowl-small" / "full" / "checkpoint.json"
    doc = json.loads(ck.read_text())
    doc.update(history=doc["history"][:1], generation=1)
    ck.write_text(json.dumps(doc))
    result = json.loads((tmp_path / "bowl-small" / "full" / "result.json").read_text())
    assert write_ablation_progress(tmp_path)["cells"]["Full"]["small"]["state"] == "done"  # its result stands
    (tmp_path / "bowl-big" / "no-k1" / "result.json").write_text(json.dumps({**json.loads(
        (tmp_path / "bowl-big" / "no-k1" / "result.json").read_text()), "generations_done": 1}))
    assert write_ablation_progress(tmp_path)["cells"]["No k1"]["big"]["state"] == "checkpointed"  # resumed past it
    (tmp_path / "bowl-big" / "no-k1" / "result.json").write_text(json.dumps({**json.loads(
        (tmp_path / "bowl-big" / "no-k1" / "result.json").read_text()), "generations_done": 2}))
    assert result["generations_done"] == 2
    (tmp_path / "bowl-small" / "full" / "result.json").unlink()
    assert write_ablation_progress(tmp_path)["cells"]["Full"]["small"]["state"] == "checkpointed"
    md = (tmp_path / "ablation-progress.md").read_text()
    assert "at gen 1" in md and "not started (9)" in md and "1 done, 1 checkpointed, 16 not started" in md, md
    r = xsim("ablate", *common, "--cell", "small:Full", "--resume")  # the share finishes from its checkpoint
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "ablation-progress.json").read_text())["cells"]["Full"]["small"]["state"] == "done"
    share = (tmp_path / "bowl-big" / "no-k1" / "checkpoint.json").read_text()
    r = xsim("ablate", *common, "--resume")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "bowl-big" / "no-k1" / "checkpoint.json").read_text() == share  # read back, not rerun
    doc = json.loads((tmp_path / "ablation.json").read_text())
    assert all(isinstance(doc["cells"][row][c]["scooped"], int) for row in doc["rows"] for c in doc["columns"])


def test_ablate_status_reads_a_study_and_needs_its_folder(tmp_path):
    r = xsim("ablate", "--status", "--out", str(tmp_path))
    assert r.returncode == 0 and "0 done, 0 checkpointed, 18 not started" in r.stdout, r.stderr
    r = xsim("ablate", "--status", "--out", str(tmp_path / "none"))
    assert r.returncode == 2 and "--status needs --out" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_an_unknown_ablation_cell_is_one_line_and_exit_code_2(tmp_path):
    r = xsim("ablate", "--objective", "analytic", "--out", str(tmp_path), "--cell", "huge:No k1")
    assert r.returncode == 2 and "--cell huge:No k1" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_transfer_writes_a_backend_by_backend_matrix_and_the_real_robot_row(tmp_path):
    r = xsim("transfer", "--backends", "mujoco,pybullet,warp", "--objective", "analytic", "--popsize", "4",
             "--generations", "3", "--executor", "serial", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "transfer.json").read_text())
    assert doc["backends"] == ["mujoco", "pybullet", "warp"]
    m = np.array(doc["matrix"])
    assert m.shape == (3, 3) and ((m >= 0) & (m <= 10)).all()
    assert doc["real_robot"]["value"] == 7.9
    assert "real robot (paper)" in (tmp_path / "transfer.md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--popsize", "1"], "popsize 1"),
    (["--bound", "k1=300:20"], "inverted"),
    (["--executor", "dask"], "--executor dask: unknown"),
    (["--device", "gpu"], "--device gpu: allowed cpu, cuda or cuda:N"),
    (["--device", "cuda"], "backend mujoco has no compute device setting"),
])
def test_bad_input_is_one_line_and_exit_code_2(tmp_path, args, message):
    r = xsim("optimize", "--objective", "analytic", "--out", str(tmp_path / "run"), *args)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_resuming_a_folder_from_another_scene_is_one_line_and_exit_code_2(tmp_path):
    optimize(PROBLEM, Budget(popsize=4, generations=1, seed=0), out=tmp_path)
    r = xsim("optimize", "--objective", "analytic", "--container", "bowl-big", "--popsize", "4", "--generations",
             "1", "--out", str(tmp_path), "--resume")
    assert r.returncode == 2 and "problem.container" in r.stderr and "bowl-medium" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
def test_real_mujoco_rollouts_drive_a_tiny_optimisation(tmp_path):
    """Three real rollouts (the seed and a population of 2, roll held so the rolled hand is
    cached): counts add up and the run folder is complete."""
    p = Problem("mujoco", "bowl-medium", "10-balls", fixed=("dangle_deg",))
    r = optimize(p, Budget(popsize=2, generations=1, seed=0), SerialEvaluator(), out=tmp_path)
    for e in [r.seed_evaluation, *r.history[0]["evaluations"]]:
        assert e["scooped"] + e["overflow"] + e["remaining"] + e["through_sheet"] == e["n_particles"] == 10
        assert e["wall_s"] > 0
    assert r.evaluations == 3 and (tmp_path / "result.json").exists()


class _Counting(SerialEvaluator):
    """A serial evaluator that records how many candidates each of its calls evaluated."""

    def __init__(self):
        self.calls = []

    def evaluate(self, objective, thetas):
        self.calls.append(len(thetas))
        return super().evaluate(objective, thetas)


def test_a_resume_of_a_finished_run_evaluates_nothing_and_leaves_its_files_as_they_are(tmp_path):
    budget = Budget(popsize=4, generations=2, seed=5)
    first = optimize(PROBLEM, budget, _Counting(), out=tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    counting = _Counting()
    again = optimize(PROBLEM, budget, counting, out=tmp_path, resume=True)
    assert counting.calls == [] and again.best_theta == first.best_theta and again.best_loss == first.best_loss
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert again.wall_s <= first.wall_s


def test_a_resume_with_more_generations_continues_to_the_uninterrupted_runs_best(tmp_path):
    """2 generations, then resumed with 5: no generation is rerun, and the run ends as one of 5."""
    short, longer = Budget(popsize=4, generations=2, seed=5), Budget(popsize=4, generations=5, seed=5)
    first = optimize(PROBLEM, short, _Counting(), out=tmp_path)
    assert first.generations_done == 2 and first.budget_extensions == []
    counting = _Counting()
    extended = optimize(PROBLEM, longer, counting, out=tmp_path, resume=True)
    whole = optimize(PROBLEM, longer, SerialEvaluator())
    assert counting.calls == [4, 4, 4]  # generations 3 to 5 only; the seed is not evaluated again
    assert extended.best_theta == whole.best_theta and extended.best_loss == whole.best_loss
    assert [h["x"] for h in extended.history] == [h["x"] for h in whole.history]
    assert extended.budget_extensions == [{"generations_from": 2, "generations_to": 5, "at_generation": 2}]
    assert json.loads((tmp_path / "manifest.json").read_text())["budget"]["generations"] == 5
    assert "extended on resume: generations 2 -> 5" in (tmp_path / "result.md").read_text()


@pytest.mark.parametrize("change, message", [
    ({"generations": 1}, "budget.generations: that run has 2, this one 1); a resume may raise the generations"),
    ({"popsize": 5, "generations": 3}, "budget.popsize: that run has 4, this one 5"),
    ({"seed": 1, "generations": 3}, "budget.seed: that run has 0, this one 1"),
])
def test_a_resume_still_refuses_another_budget_than_more_generations(tmp_path, change, message):
    optimize(PROBLEM, Budget(popsize=4, generations=2, seed=0), out=tmp_path)
    with pytest.raises(OptimizeError, match=re.escape(message)):
        optimize(PROBLEM, Budget(**{"popsize": 4, "generations": 2, "seed": 0, **change}), out=tmp_path, resume=True)


@pytest.mark.parametrize("nudge, resumes", [(1e-6, True), (1e-2, False)])
def test_a_resume_accepts_bounds_from_another_platform_s_perception_and_refuses_other_bounds(tmp_path, nudge, resumes):
    """Bounds derived on another machine, a fraction ``nudge`` of a1's width apart: noise (1e-6)
    resumes and ends as the uninterrupted run; 1e-2 of the width is another run."""
    optimize(PROBLEM, Budget(popsize=4, generations=2, seed=3), out=tmp_path)
    path = tmp_path / "manifest.json"
    doc = json.loads(path.read_text())
    a1 = doc["bounds"]["a1"]
    a1["lower"] += nudge * (a1["upper"] - a1["lower"])
    path.write_text(json.dumps(doc))
    longer = Budget(popsize=4, generations=4, seed=3)
    if resumes:
        resumed = optimize(PROBLEM, longer, out=tmp_path, resume=True)
        whole = optimize(PROBLEM, longer, SerialEvaluator())
        assert [h["x"] for h in resumed.history] == [h["x"] for h in whole.history]
        assert resumed.best_loss == pytest.approx(whole.best_loss, rel=1e-4)
    else:
        with pytest.raises(OptimizeError, match=re.escape("bounds.a1.lower: that run has")):
            optimize(PROBLEM, longer, out=tmp_path, resume=True)


def test_a_resume_of_a_finished_run_without_its_checkpoint_refuses_instead_of_starting_over(tmp_path):
    optimize(PROBLEM, Budget(popsize=4, generations=2, seed=0), out=tmp_path)
    result = (tmp_path / "result.json").read_text()
    (tmp_path / "checkpoint.json").unlink()  # a report folder kept with its result only
    with pytest.raises(OptimizeError, match="a finished run without its checkpoint.json"):
        optimize(PROBLEM, Budget(popsize=4, generations=2, seed=0), out=tmp_path, resume=True)
    assert (tmp_path / "result.json").read_text() == result


def test_cli_resume_with_more_generations_says_the_run_was_extended(tmp_path):
    args = ["optimize", "--objective", "analytic", "--popsize", "3", "--executor", "serial", "--out", str(tmp_path)]
    assert xsim(*args, "--generations", "2").returncode == 0
    r = xsim(*args, "--generations", "3", "--resume")
    assert r.returncode == 0, r.stderr
    assert "extended on resume: generations 2 -> 3" in r.stdout
    assert json.loads((tmp_path / "result.json").read_text())["generations_done"] == 3


def _descendants(pid: int) -> list[int]:
    """Every live process under ``pid`` (read from /proc; zombies count as gone)."""
    from pathlib import Path

    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                state, ppid = (d / "stat").read_text().rsplit(")", 1)[1].split()[:2]
            except OSError:
                continue
            if state != "Z":
                children.setdefault(int(ppid), []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_ends_a_pooled_run_with_its_workers_and_leaves_a_resumable_checkpoint(tmp_path):
    import signal
    import subprocess
    import time

    from _harness import XSIM, checkpoint_generation

    args = ["optimize", "--objective", "analytic", "--analytic-delay", "2", "--executor", "local", "--workers", "2",
            "--popsize", "4", "--generations", "3", "--out", str(tmp_path)]
    proc = subprocess.Popen([*XSIM, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while checkpoint_generation(tmp_path) < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert checkpoint_generation(tmp_path) >= 1, proc.stderr.read() if proc.poll() is not None else "no checkpoint"
    workers = _descendants(proc.pid)
    assert len(workers) >= 2  # the forkserver and its workers
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143
    deadline = time.monotonic() + 15
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)]  # none left computing what nobody collects
    r = xsim(*args, "--resume")  # the finished generations were kept
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "result.json").read_text())["generations_done"] == 3
