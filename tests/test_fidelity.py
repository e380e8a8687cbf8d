"""Claims about fidelity levels and multi-fidelity optimisation: levels are data per backend and
unknown ones are refused in one line; ``--fidelity faithful`` is the optimiser unchanged;
``multi`` searches on the cheap level yet reports (and stops on) faithful evaluations, and
resumes after kill -9 to the uninterrupted result; ``xsim fidelity`` measures rank correlation,
top-3 agreement and speed-up, resumably.

As in tests/test_optimize.py the mechanism is exercised with the analytic stand-in
(``AnalyticObjective``; a cheap level moves its optimum by ``ANALYTIC_SHIFT``); the scene
updates of the real levels are checked on the scene they build, without an engine.
"""

import dataclasses
import json

import numpy as np
import pytest
from scipy.stats import spearmanr

from xsim.optimize.cmaes import optimize
from xsim.optimize.problem import Budget, OptimizeError, Problem
from xsim.optimize.run_folder import manifest_of
from xsim.optimize.evaluators import SerialEvaluator
from xsim.optimize.objectives import Evaluation, ScoopObjective, objective_at
from xsim.backends.base import get_backend, installed_backends
from xsim.optimize.fidelity import Fidelity, FidelityError, apply_updates, default_cheap, level_updates, levels_of
from xsim.studies.fidelity import NOISE, RHO_MIN, run_fidelity_study, summarise
from _harness import kill_9_mid_optimize, kill_9_when, xsim

PROBLEM = Problem("mujoco", "bowl-medium", "10-balls", objective="analytic")
SMALL = Budget(popsize=5, generations=6, seed=11)
MULTI = Fidelity("multi", "coarse")


# --- levels as data ---------------------------------------------------------------------------
def test_every_backend_has_a_faithful_level_without_updates_and_a_defined_default_cheap_level():
    for backend in installed_backends():
        levels = levels_of(backend)
        assert levels["faithful"] == {}
        cheap = default_cheap(backend)
        assert cheap is None or (cheap in levels and cheap != "faithful")
        if get_backend(backend).can("particles"):  # a scooping backend offers a cheaper level or says why not
            assert cheap is not None or get_backend(backend).NO_CHEAP_LEVEL
    assert default_cheap("mujoco") == "coarse-dt2"  # the fidelity study's pick
    assert default_cheap("warp") is None  # its study: no level ranks like faithful
    with pytest.raises(FidelityError, match="backend warp has no default cheap level: no level ranks"):
        Fidelity("multi").resolved("warp")
    assert Fidelity("multi", "coarse").resolved("warp").cheap_level == "coarse"  # named: searched on anyway


def test_an_undefined_level_is_refused_naming_the_allowed_ones():
    with pytest.raises(FidelityError, match="allowed: faithful, medium, coarse, coarse-dt2, dt2"):
        level_updates("mujoco", "coarse-substeps5")  # a warp level, not a mujoco one
    with pytest.raises(FidelityError, match="has no default cheap level; its levels: faithful"):
        Fidelity("multi").resolved("static")


def test_a_level_updates_the_sheet_and_merges_its_settings_into_the_scenes_own():
    obj = ScoopObjective("warp", "bowl-medium", "10-balls", settings=(("warp", (("device", "cpu"),)),))
    theta = Problem("warp", "bowl-medium", "10-balls").seed_theta()
    faithful = obj.scene(theta)[0]
    cheap = dataclasses.replace(obj, updates=tuple(level_updates("warp", "coarse-substeps5").items())).scene(theta)[0]
    assert (faithful.hand.sheet.rings, faithful.hand.sheet.rim_steps) == ("default", 72)
    assert (cheap.hand.sheet.rings, cheap.hand.sheet.rim_steps) == (2, 24)
    assert cheap.settings["warp"] == {"device": "cpu", "substeps": 5}
    # MuJoCo's scoop step: one key changed, the scoop's other MuJoCo settings and warp's kept
    scene = apply_updates(faithful, level_updates("mujoco", "coarse-dt2"))
    assert scene.settings["mujoco"] == {**faithful.settings["mujoco"], "dt": 0.002} != faithful.settings["mujoco"]
    assert scene.settings["warp"] == {"device": "cpu"}


def test_objective_at_faithful_is_the_problems_own_objective():
    p = Problem("mujoco", "bowl-medium", "10-balls")
    assert objective_at(p, "faithful") == p.make_objective()
    assert objective_at(p, "coarse").updates == (("hand.sheet.rim_steps", 24), ("hand.sheet.rings", 2))


# --- the optimiser's modes --------------------------------------------------------------------
def test_fidelity_faithful_is_todays_run_and_its_manifest():
    plain = optimize(PROBLEM, SMALL, SerialEvaluator())
    faithful = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=Fidelity("faithful"))
    timeless = lambda r: [{k: v for k, v in h.items() if k != "wall_s"} for h in r.history]  # noqa: E731
    assert faithful.best_theta == plain.best_theta and timeless(faithful) == timeless(plain)
    assert "fidelity" not in manifest_of(PROBLEM, SMALL, True, Fidelity("faithful"))
    assert plain.manifest == manifest_of(PROBLEM, SMALL, True)


def test_cheap_searches_and_scores_on_the_cheap_objective():
    cheap_obj = objective_at(PROBLEM, "coarse")
    cheap = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=Fidelity("cheap", "coarse"))
    by_hand = optimize(PROBLEM, SMALL, SerialEvaluator(), objective=cheap_obj)
    assert cheap.best_theta == by_hand.best_theta and cheap.best_loss == by_hand.best_loss
    assert cheap.fidelity["reported_level"] == "coarse"
    assert cheap.best_loss == cheap_obj(cheap.best["theta"]).loss != PROBLEM.make_objective()(cheap.best["theta"]).loss


@pytest.fixture(scope="module")
def multi_run():
    return optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=MULTI)


def test_multis_reported_best_is_a_faithful_evaluation_not_a_cheap_one(multi_run):
    r = multi_run
    faithful, cheap = PROBLEM.make_objective(), objective_at(PROBLEM, "coarse")
    assert r.best_loss == faithful(r.best["theta"]).loss
    assert r.best_loss != cheap(r.best["theta"]).loss  # the stand-in's cheap level is biased
    # every generation's best (by the cheap loss) was re-evaluated faithfully; the history's
    # best_loss and best so far are those faithful numbers
    judged = []
    for h in r.history:
        i = h["cheap"]["best_index"]
        assert h["cheap"]["best_loss"] == min(e["loss"] for e in h["evaluations"]) == h["evaluations"][i]["loss"]
        assert h["faithful"]["evaluation"]["theta"] == h["evaluations"][i]["theta"]
        assert h["best_loss"] == faithful(h["evaluations"][i]["theta"]).loss and h["median_loss"] is None
        assert h["evaluations_level"] == "coarse"
        judged.append(h["best_loss"])
        assert h["best_so_far_loss"] == min(judged)
    finals = [t["faithful"]["loss"] for t in r.fidelity["final_top3"]]
    assert len(finals) == 3 and r.best_loss == min(judged + finals)
    # the seed is faithful too, with its cheap score beside it
    assert r.seed_evaluation["loss"] == faithful(PROBLEM.seed_theta()).loss
    assert r.fidelity["seed_evaluation_cheap"]["loss"] == cheap(PROBLEM.seed_theta()).loss


def test_multi_searches_exactly_as_a_cheap_run_and_counts_both_kinds_of_rollout(multi_run):
    cheap = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=Fidelity("cheap", "coarse"))
    assert [h["x"] for h in multi_run.history] == [h["x"] for h in cheap.history]
    n = multi_run.fidelity["evaluations"]
    fresh = sum(not t["reused"] for t in multi_run.fidelity["final_top3"])
    assert n == {"cheap": SMALL.popsize * SMALL.generations + 1, "faithful": SMALL.generations + 1 + fresh}
    assert multi_run.evaluations == n["cheap"] + n["faithful"]


class _FloorAt:
    """Scores ``scale`` x (-1 where the first box coordinate x exceeds ``x0``, else -x/2); floor -1."""

    penalty, floor = 3.0, -1.0

    def __init__(self, x0, scale=1.0):
        self.x0, self.scale, self.lower, self.upper = x0, scale, PROBLEM.bounds().lower, PROBLEM.bounds().upper

    def __call__(self, theta):
        x = (theta[0] - self.lower[0]) / (self.upper[0] - self.lower[0])
        loss = self.scale * (-1.0 if x > self.x0 else -0.5 * x)
        return Evaluation(theta=list(theta), loss=loss, raw_loss=loss)


def test_multi_stops_at_the_floor_of_the_faithful_loss_not_of_the_cheap_one():
    # half the first generation reaches the floor on the cheap level, never on the faithful one
    # (half the loss): a cheap run stops there, a multi run goes on (until pycma's own criteria:
    # its flat fitness, tolfun, ends it a generation later)
    cheap = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=Fidelity("cheap", "coarse"),
                     cheap_objective=_FloorAt(0.5), evaluate_seed=False)
    assert cheap.generations_done == 1 and "ftarget" in cheap.stop
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=MULTI, objective=_FloorAt(0.5, 0.5),
                 cheap_objective=_FloorAt(0.5), evaluate_seed=False)
    assert r.history[0]["cheap"]["best_loss"] == -1.0
    assert r.generations_done > 1 and "ftarget" not in r.stop and r.best_loss == -0.5
    # the faithful re-evaluation of generation 1's best reaches the floor: stop there, although
    # the cheap level is far from it
    r = optimize(PROBLEM, SMALL, SerialEvaluator(), fidelity=MULTI, objective=_FloorAt(0.5),
                 cheap_objective=_FloorAt(0.5, 0.2), evaluate_seed=False)
    assert r.generations_done == 1 and r.stop["ftarget"] == -1.0 and r.best_loss == -1.0
    assert r.fidelity["final_top3"] == [] and "floor" in r.fidelity["final_top3_note"]


def test_a_resume_with_another_fidelity_plan_is_refused(tmp_path):
    optimize(PROBLEM, Budget(popsize=4, generations=1, seed=0), out=tmp_path, fidelity=MULTI)
    with pytest.raises(OptimizeError, match="fidelity.mode: that run has 'multi', this one 'cheap'"):
        optimize(PROBLEM, Budget(popsize=4, generations=1, seed=0), out=tmp_path, resume=True,
                 fidelity=Fidelity("cheap", "coarse"))
    with pytest.raises(OptimizeError, match="fidelity: that run has"):
        optimize(PROBLEM, Budget(popsize=4, generations=1, seed=0), out=tmp_path, resume=True)


def test_a_multi_run_extended_on_resume_ends_as_the_longer_uninterrupted_run(tmp_path):
    short, longer = Budget(popsize=4, generations=2, seed=5), Budget(popsize=4, generations=5, seed=5)
    first = optimize(PROBLEM, short, SerialEvaluator(), out=tmp_path, fidelity=MULTI)
    extended = optimize(PROBLEM, longer, SerialEvaluator(), out=tmp_path, resume=True, fidelity=MULTI)
    whole = optimize(PROBLEM, longer, SerialEvaluator(), fidelity=MULTI)
    assert first.generations_done == 2 and extended.generations_done == 5
    assert extended.best_theta == whole.best_theta and extended.best_loss == whole.best_loss
    assert extended.fidelity["final_top3"] == whole.fidelity["final_top3"] != first.fidelity["final_top3"]


def test_kill_9_mid_multi_fidelity_run_then_resume_ends_with_the_uninterrupted_result(tmp_path):
    args = ["optimize", "--objective", "analytic", "--analytic-delay", "0.05", "--popsize", "5", "--generations", "8",
            "--seed", "11", "--executor", "serial", "--fidelity", "multi", "--cheap-level", "coarse"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    kill_9_mid_optimize(args, killed)
    r = xsim(*args, "--out", str(killed), "--resume")
    assert r.returncode == 0, r.stderr
    assert "fidelity multi: searched on level coarse" in r.stdout
    assert xsim(*args, "--out", str(whole)).returncode == 0
    a, b = (json.loads((d / "result.json").read_text()) for d in (killed, whole))
    assert a["best_theta"] == b["best_theta"] and a["best_loss"] == b["best_loss"]
    assert a["generations_done"] == b["generations_done"] == 8
    assert [h["x"] for h in a["history"]] == [h["x"] for h in b["history"]]
    assert [h["faithful"] for h in a["history"]] == [h["faithful"] for h in b["history"]]
    assert a["fidelity"]["final_top3"] == b["fidelity"]["final_top3"]
    assert a["fidelity"]["evaluations"] == b["fidelity"]["evaluations"]
    assert a["manifest"]["fidelity"] == {"mode": "multi", "cheap_level": "coarse",
                                         "cheap_updates": {"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24}}
    assert (killed / "convergence.png").stat().st_size > 0


@pytest.mark.parametrize("args, message", [
    (["--fidelity", "medium"], "--fidelity medium: allowed faithful, cheap, multi"),
    (["--fidelity", "cheap", "--cheap-level", "fine"],
     "fidelity level 'fine' is not defined for mujoco; allowed: faithful, medium, coarse, coarse-dt2, dt2"),
    (["--fidelity", "multi", "--cheap-level", "faithful"], "the cheap level must be a cheaper one"),
    (["--cheap-level", "coarse"], "--cheap-level coarse: only with --fidelity cheap or multi"),
    (["--cheap-level", "mujoco=coarse"], "--cheap-level mujoco=coarse: only with --fidelity cheap or multi"),
    (["--fidelity", "multi", "--cheap-level", "mujoco="], "--cheap-level mujoco=: expected LEVEL or BACKEND=LEVEL"),
])
def test_bad_fidelity_input_is_one_line_and_exit_code_2(tmp_path, args, message):
    r = xsim("optimize", "--objective", "analytic", "--out", str(tmp_path / "run"), *args)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "run").exists()


def test_ablate_and_transfer_take_the_same_fidelity_switch(tmp_path):
    common = ["--objective", "analytic", "--popsize", "3", "--generations", "2", "--executor", "serial",
              "--fidelity", "multi"]
    r = xsim("ablate", *common, "--out", str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "a" / "ablation.json").read_text())
    assert doc["fidelity"] == {"mode": "multi", "cheap_level": default_cheap("mujoco"), "reported_level": "faithful"}
    run = json.loads((tmp_path / "a" / "bowl-big" / "full" / "result.json").read_text())
    assert doc["cells"]["Full"]["big"]["loss"] == run["best_loss"] == min(
        [h["best_loss"] for h in run["history"]] + [t["faithful"]["loss"] for t in run["fidelity"]["final_top3"]])
    r = xsim("transfer", "--backends", "mujoco,warp", *common, "--out", str(tmp_path / "t"))
    assert r.returncode == 2 and "backend warp has no default cheap level" in r.stderr, r.stderr
    r = xsim("transfer", "--backends", "mujoco,warp", *common, "--cheap-level", "pybullet=coarse", "--out",
             str(tmp_path / "t"))
    assert r.returncode == 2 and "pybullet is not one of this run's backends (mujoco, warp)" in r.stderr, r.stderr
    r = xsim("transfer", "--backends", "mujoco,warp", *common, "--cheap-level", "warp=coarse", "--out",
             str(tmp_path / "t"))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "t" / "transfer.json").read_text())
    assert doc["fidelity"]["cheap_level"] == {"mujoco": default_cheap("mujoco"), "warp": "coarse"}
    assert "evaluated on the faithful level" in (tmp_path / "t" / "transfer.md").read_text()


# --- xsim fidelity ----------------------------------------------------------------------------
def test_the_study_correlates_losses_and_picks_the_cheapest_level_above_the_threshold(tmp_path):
    r = xsim("fidelity", "--objective", "analytic", "--n", "10", "--executor", "serial", "--levels", "coarse,medium",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "fidelity-mujoco-bowl-medium-10-balls.json").read_text())
    ev = doc["evaluations"]
    lf, lc = [e["loss"] for e in ev["faithful"]], [e["loss"] for e in ev["coarse"]]
    s = doc["summary"]["levels"]["coarse"]
    assert s["spearman_rho"] == pytest.approx(spearmanr(lf, lc).statistic)
    assert s["top3_overlap"] == len(set(np.argsort(lf, kind="stable")[:3]) & set(np.argsort(lc, kind="stable")[:3]))
    assert s["speedup"] == pytest.approx(s["cpu_s_per_rollout"] ** -1 * doc["summary"]["levels"]["faithful"]
                                         ["cpu_s_per_rollout"])
    # the candidates: a Latin hypercube of the unit box, one per stratum of every parameter
    b = Problem("mujoco", "bowl-medium", "10-balls").bounds()
    x = (np.array(doc["candidates"]) - b.lower) / (b.upper - b.lower)
    assert all(sorted(np.floor(x[:, j] * 10).astype(int)) == list(range(10)) for j in range(5))
    assert "Pick:" in (tmp_path / "fidelity-mujoco-bowl-medium-10-balls.md").read_text()
    assert "pick:" in r.stdout


def _doc(faithful, levels, cpu):
    def ev(losses):
        return [{"loss": v, "scooped": 0, "n_particles": 10, "penalised": False, "detail": {}} for v in losses]

    names = list(levels)
    return {"evaluations": {"faithful": ev(faithful), **{n: ev(v) for n, v in levels.items()}},
            "timing": {n: [cpu[n]] * len(faithful) for n in ["faithful", *names]}}, names


def test_the_pick_is_the_cheapest_level_with_rho_at_least_0_8_or_none():
    f = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    doc, names = _doc(f, {"good": f, "bad": f[::-1], "good-but-dear": f}, {"faithful": 10.0, "good": 2.0, "bad": 1.0,
                                                                            "good-but-dear": 5.0})
    s = summarise(doc, names)
    assert s["pick"] == "good" and s["levels"]["bad"]["spearman_rho"] < RHO_MIN
    assert s["levels"]["good"]["speedup"] == 5.0 and s["levels"]["good"]["top3_overlap"] == 3
    doc, names = _doc(f, {"bad": f[::-1], "flat": [0.0] * 6}, {"faithful": 10.0, "bad": 1.0, "flat": 1.0})
    s = summarise(doc, names)
    assert s["pick"] is None and s["levels"]["flat"]["spearman_rho"] is None and s["pick_note"].startswith("none")


def test_the_noise_floor_is_never_picked_and_a_low_floor_is_said_to_cap_the_threshold():
    f = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    noisy = [0.3, 0.1, 0.2, 0.6, 0.4, 0.5]  # rho 0.66: another pour reorders neighbours
    doc, names = _doc(f, {NOISE: f, "coarse": f[::-1]}, {"faithful": 10.0, NOISE: 1.0, "coarse": 2.0})
    s = summarise(doc, names)
    assert s["pick"] is None and s["noise_floor_rho"] == 1.0 and "asks more" not in s["pick_note"]
    doc, names = _doc(f, {NOISE: noisy, "coarse": noisy}, {"faithful": 10.0, NOISE: 10.0, "coarse": 2.0})
    s = summarise(doc, names)
    assert s["noise_floor_rho"] < RHO_MIN and s["pick"] is None
    assert "asks more than the faithful level repeats between two pours" in s["pick_note"]


def test_a_study_killed_mid_way_resumes_to_the_uninterrupted_document(tmp_path):
    args = ["fidelity", "--objective", "analytic", "--analytic-delay", "0.1", "--n", "8", "--executor", "serial",
            "--levels", "coarse"]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    path = killed / "fidelity-mujoco-bowl-medium-10-balls.json"

    def done():
        try:
            return sum(e is not None for e in json.loads(path.read_text())["evaluations"]["faithful"])
        except (OSError, ValueError, KeyError):
            return -1

    kill_9_when(args, killed, done, 3)
    k = done()
    assert 3 <= k < 8, "the study must be killed mid-way"
    # what a stopped study has is readable: its Markdown says how far it got
    md = path.with_suffix(".md").read_text()
    assert f"**Partial:** {min(k, json.loads(path.read_text())['summary']['levels']['coarse']['n'])} of 8" in md, md
    r = xsim(*args, "--out", str(killed))
    assert r.returncode == 2 and "pass --resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert xsim(*args, "--out", str(killed), "--resume").returncode == 0
    assert xsim(*args, "--out", str(whole)).returncode == 0
    a, b = (json.loads((d / path.name).read_text()) for d in (killed, whole))
    assert a["candidates"] == b["candidates"] and a["sessions"] == 2
    strip = lambda evs: [{k: v for k, v in e.items() if k != "wall_s"} for e in evs]  # noqa: E731
    assert all(strip(a["evaluations"][n]) == strip(b["evaluations"][n]) for n in ("faithful", "coarse"))
    assert a["summary"]["levels"]["coarse"]["spearman_rho"] == b["summary"]["levels"]["coarse"]["spearman_rho"]
    r = xsim(*args[:-2], "--n", "9", "--out", str(killed), "--resume")
    assert r.returncode == 2 and "n_candidates" in r.stderr


def test_a_resume_may_add_a_level_without_rerunning_faithful_and_reports_both(tmp_path):
    calls = []

    class Counting(SerialEvaluator):
        def evaluate(self, objective, thetas):
            calls.append((objective.shift, len(thetas)))
            return super().evaluate(objective, thetas)

    kw = dict(n=5, objective="analytic", out=tmp_path, evaluator=Counting())
    first = run_fidelity_study("mujoco", levels=["coarse"], **kw)
    calls.clear()
    both = run_fidelity_study("mujoco", levels=["medium"], resume=True, **kw)
    assert sum(k for _, k in calls) == 5 and all(shift > 0 for shift, _ in calls)  # medium only
    assert list(both["summary"]["levels"]) == ["faithful", "coarse", "medium"]
    assert both["summary"]["levels"]["coarse"] == first["summary"]["levels"]["coarse"]
    assert both["evaluations"]["faithful"] == first["evaluations"]["faithful"]


def test_the_study_refuses_an_undefined_level_in_one_line(tmp_path):
    r = xsim("fidelity", "--objective", "analytic", "--levels", "coarse,tiny", "--out", str(tmp_path))
    assert r.returncode == 2 and "fidelity level 'tiny' is not defined for mujoco" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_the_study_scores_the_hand_it_is_given_in_a_file_of_its_own(tmp_path):
    r = xsim("fidelity", "--objective", "analytic", "--n", "4", "--executor", "serial", "--levels", "coarse-dt2",
             "--hand", "spoon", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "fidelity-mujoco-bowl-medium-10-balls-spoon.json").read_text())
    assert doc["manifest"]["hand"] == "spoon" and "hand spoon" in (tmp_path / "fidelity-mujoco-bowl-medium-"
                                                                   "10-balls-spoon.md").read_text()
    # the rollout it stands for: the spoon's scene at the level's time step, the sheet's mesh updates inert
    spoon = objective_at(Problem("mujoco", "bowl-medium", "10-balls", hand="spoon"), "coarse-dt2")
    scene = spoon.scene(Problem("mujoco", "bowl-medium", "10-balls").seed_theta())[0]
    assert spoon.hand == "spoon" and scene.hand.model == "spoon" and scene.settings["mujoco"]["dt"] == 0.002
    r = xsim("fidelity", "--objective", "analytic", "--hand", "fork", "--out", str(tmp_path))
    assert r.returncode == 2 and "--hand fork" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_study_rejects_too_few_candidates():
    with pytest.raises(ValueError, match="at least 4"):
        run_fidelity_study("mujoco", n=3, objective="analytic", out="/nonexistent-never-written")


def test_the_spoon_has_no_default_cheap_level_on_mujoco_and_multi_says_why(tmp_path):
    assert default_cheap("mujoco", "spoon") is None and default_cheap("mujoco", "sheet") == "coarse-dt2"
    args = ("optimize", "--objective", "analytic", "--hand", "spoon", "--popsize", "3", "--generations", "1",
            "--executor", "serial", "--fidelity", "multi")
    r = xsim(*args, "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "mujoco with the spoon has no default cheap level: on the rigid spoon coarse-dt2" in r.stderr
    r = xsim(*args, "--cheap-level", "coarse-dt2", "--out", str(tmp_path / "b"))  # named: searched on anyway
    assert r.returncode == 0, r.stderr


def test_optimize_starts_from_the_seed_along_the_direction_asked_and_refuses_an_unknown_one(tmp_path):
    r = xsim("optimize", "--objective", "analytic", "--direction", "Q", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "--direction Q: unknown; allowed: N, NE" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()
    seeds = {}
    for d in ("N", "E"):
        r = xsim("optimize", "--objective", "analytic", "--direction", d, "--popsize", "2", "--generations", "1",
                 "--executor", "serial", "--container", "irregular-big", "--out", str(tmp_path / d))
        assert r.returncode == 0, r.stderr
        assert json.loads((tmp_path / d / "manifest.json").read_text())["problem"]["direction"] == d
        seeds[d] = json.loads((tmp_path / d / "result.json").read_text())["seed_evaluation"]["theta"]
    # the seed follows the direction's compass profile: the irregular bowl's N and E profiles differ by 5 1/m in k1
    assert abs(seeds["N"][0] - seeds["E"][0]) > 1.0
