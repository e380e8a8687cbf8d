"""``xsim softrigid``: the soft hand against a rigid spoon, each optimised per container.

The machinery (cells, shares, resume, the table read from run folders, the claim's range) runs on
the analytic stand-in objective, which is cheap; the rollouts themselves are the optimiser's and
the spoon's own tests (test_optimize.py, test_spoon.py).
"""

from __future__ import annotations

import json

import pytest

from _harness import xsim

COMMON = ("--objective", "analytic", "--popsize", "3", "--generations", "2", "--executor", "serial")


def _table(folder):
    return json.loads((folder / "soft-vs-rigid.json").read_text())


def test_every_cell_is_an_optimisation_of_its_own_hand_and_the_table_adds_them_up(tmp_path):
    r = xsim("softrigid", *COMMON, "--backends", "mujoco", "--container", "bowl-medium", "--container", "bowl-small",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for c in ("bowl-medium", "bowl-small"):
        for hand in ("sheet", "spoon"):
            manifest = json.loads((tmp_path / "mujoco" / c / hand / "manifest.json").read_text())
            assert manifest["problem"]["container"] == c
            assert manifest["problem"].get("hand", "sheet") == hand
    doc = _table(tmp_path)
    assert doc["cells"] == {"done": 4, "checkpointed": 0, "not started": 0}
    rows = {r["container"]: r for r in doc["rows"]}
    # the project page's range is 67-110 mm of opening: the small bowl (72 mm) is in it, the medium (112 mm) is not
    assert rows["bowl-small"]["in_claim_range"] and not rows["bowl-medium"]["in_claim_range"]
    for row in rows.values():
        best = {h: json.loads((tmp_path / "mujoco" / row["container"] / h / "result.json").read_text())["best"]
                for h in ("sheet", "spoon")}
        assert row["difference"] == best["sheet"]["scooped"] - best["spoon"]["scooped"]
    total = doc["totals"]["mujoco"]
    assert total["all"]["containers"] == 2 and total["all"]["n"] == 20
    assert total["all"]["sheet"] == sum(r["sheet"]["best"]["scooped"] for r in rows.values())
    assert total["claim range"]["containers"] == 1
    md = (tmp_path / "soft-vs-rigid.md").read_text()
    assert "4 done, 0 checkpointed, 0 not started" in md and "bowl-small (72) *" in md
    assert (tmp_path / "soft-vs-rigid.png").read_bytes()[:4] == b"\x89PNG"


def test_shares_fill_one_table_and_resume_reruns_nothing(tmp_path):
    r = xsim("softrigid", *COMMON, "--backends", "mujoco", "--container", "bowl-small", "--cell",
             "mujoco:bowl-small:spoon", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = _table(tmp_path)
    assert doc["containers"] == ["bowl-small"]  # the study holds what its runs asked for
    assert doc["cells"] == {"done": 1, "checkpointed": 0, "not started": 1}
    assert "difference" not in doc["rows"][0] and doc["totals"] == {}
    r = xsim("softrigid", *COMMON, "--container", "plate-small", "--cell", "mujoco:plate-small:sheet", "--out",
             str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = _table(tmp_path)
    assert doc["containers"] == ["bowl-small", "plate-small"]
    assert doc["cells"] == {"done": 2, "checkpointed": 0, "not started": 2}
    # two shares side by side can each write study.json from what they saw: the run folders complete it
    study = json.loads((tmp_path / "study.json").read_text())
    (tmp_path / "study.json").write_text(json.dumps({**study, "containers": ["bowl-small"]}))
    r = xsim("softrigid", "--status", "--out", str(tmp_path))
    assert r.returncode == 0 and _table(tmp_path)["containers"] == ["bowl-small", "plate-small"], r.stderr
    before = (tmp_path / "mujoco" / "bowl-small" / "spoon" / "checkpoint.json").read_text()
    r = xsim("softrigid", *COMMON, "--backends", "mujoco", "--container", "bowl-small", "--container", "plate-small",
             "--resume", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "mujoco" / "bowl-small" / "spoon" / "checkpoint.json").read_text() == before
    assert _table(tmp_path)["cells"]["done"] == 4
    r = xsim("softrigid", "--status", "--out", str(tmp_path))
    assert r.returncode == 0 and "4 done, 0 checkpointed, 0 not started" in r.stdout, r.stderr


def test_bad_requests_are_one_line_and_exit_code_2(tmp_path):
    cases = [
        (("--cell", "mujoco:bowl-huge:spoon"), "bowl-huge"),
        (("--cell", "mujoco:bowl-small:fork"), "'fork'"),
        (("--cell", "mujoco:bowl-small"), "BACKEND:CONTAINER:HAND"),
        (("--cell", "nosuch:bowl-small:sheet"), "'nosuch'"),
        (("--backends", "mujoco", "--container", "vase"), "vase"),
        ((), "--backends"),
        (("--backends", "warp", "--device", "cpu", "--roll-device", "cuda:x"), "--roll-device cuda:x: allowed"),
        (("--backends", "warp", "--roll-device", "cpu"), "--roll-device cpu: needs --device"),
        (("--backends", "mujoco", "--executor", "lockstep", "--workers", "0"), "workers 0: need at least 1"),
    ]
    for args, needle in cases:
        r = xsim("softrigid", *COMMON, *args, "--out", str(tmp_path / "s"))
        assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
    r = xsim("softrigid", "--status", "--out", str(tmp_path))
    assert r.returncode == 2 and "study.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = xsim("softrigid", *COMMON, "--cell", "mujoco:bowl-small:sheet", "--out", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    r = xsim("softrigid", *COMMON, "--media", "20-balls", "--cell", "mujoco:bowl-small:sheet", "--out",
             str(tmp_path / "m"))
    assert r.returncode == 2 and "10-balls" in r.stderr and "20-balls" in r.stderr, r.stderr


def test_multi_runs_the_spoon_faithful_on_mujoco_and_says_so(tmp_path):
    r = xsim("softrigid", *COMMON, "--backends", "mujoco", "--container", "bowl-small", "--fidelity", "multi",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    fid = {h: json.loads((tmp_path / "mujoco" / "bowl-small" / h / "manifest.json").read_text()).get("fidelity")
           for h in ("sheet", "spoon")}
    assert fid["sheet"]["mode"] == "multi" and fid["sheet"]["cheap_level"] == "coarse-dt2"
    assert fid["spoon"] is None  # faithful: the spoon's own fidelity study found no cheap level
    assert "mujoco spoon cells: faithful, not multi" in r.stdout and "rho +0.40" in r.stdout
    row = _table(tmp_path)["rows"][0]
    assert (row["sheet"]["fidelity"], row["spoon"]["fidelity"]) == ("multi (coarse-dt2)", "faithful")


def test_a_share_without_containers_belongs_to_the_whole_study(tmp_path):
    r = xsim("softrigid", *COMMON, "--cell", "mujoco:bowl-small:spoon", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    doc = _table(tmp_path)
    assert len(doc["containers"]) == 12 and doc["cells"] == {"done": 1, "checkpointed": 0, "not started": 23}


def test_pours_replay_each_finished_optimum_and_a_resume_keeps_them(tmp_path):
    args = (*COMMON, "--backends", "mujoco", "--container", "bowl-small", "--pours", "3", "--out", str(tmp_path))
    r = xsim("softrigid", *args)
    assert r.returncode == 0, r.stderr
    for hand in ("sheet", "spoon"):
        folder = tmp_path / "mujoco" / "bowl-small" / hand
        best = json.loads((folder / "result.json").read_text())["best"]
        pours = json.loads((folder / "pours.json").read_text())
        assert sorted(pours["pours"], key=int) == ["0", "1", "2"] and pours["theta"] == best["theta"]
        assert pours["pours"]["0"]["scooped"] == best["scooped"]  # the optimisation's own pour
    row = _table(tmp_path)["rows"][0]
    # the analytic stand-in has no pour: every replay scoops what the optimum did
    assert row["sheet"]["pours"]["n"] == 3 and row["sheet"]["pours"]["std"] == 0.0
    assert row["difference_over_pours"] == row["difference"]
    assert "over 3 pours" in (tmp_path / "soft-vs-rigid.md").read_text()
    before = (tmp_path / "mujoco" / "bowl-small" / "spoon" / "pours.json").read_text()
    assert xsim("softrigid", *args, "--resume").returncode == 0
    assert (tmp_path / "mujoco" / "bowl-small" / "spoon" / "pours.json").read_text() == before
    r = xsim("softrigid", *COMMON, "--pours", "0", "--cell", "mujoco:bowl-small:sheet", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--pours 0" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_device_this_machine_lacks_is_refused_before_any_rollout_not_scored_as_failed_scoops(tmp_path):
    wp = pytest.importorskip("warp")
    if wp.get_cuda_device_count():
        pytest.skip("this machine has a CUDA device")
    cases = [(("--device", "cuda"), "--device cuda: warp device 'cuda' asked for, but this machine has no CUDA device"),
             (("--device", "cpu", "--roll-device", "cuda"),
              "--device cpu --roll-device cuda: warp roll device 'cuda' asked for")]
    for args, needle in cases:
        r = xsim("softrigid", *COMMON, "--cell", "warp:bowl-medium:sheet", *args, "--out", str(tmp_path / "s"))
        assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "s" / "warp").exists()  # no cell was run, or written as done
    # below the command line too: a population asking for it raises, it is no candidate's failure
    from xsim.backends.base import BackendUnavailable
    from xsim.optimize.objectives import ScoopObjective, scoop_batch
    from xsim.scoop.trajectory import trajectory_of

    obj = ScoopObjective("warp", "bowl-medium", "10-balls", settings=(("warp", (("device", "cuda"),)),))
    scene = obj.scene(trajectory_of("bowl-medium", None).theta.tolist())[0]
    for population in ([scene], [scene, scene]):
        with pytest.raises(BackendUnavailable, match="no CUDA device"):
            scoop_batch("warp", population, media="10-balls")


def test_a_pour_replay_that_raised_is_not_counted_and_a_resume_replays_only_it(tmp_path):
    from xsim.optimize.problem import Problem
    from xsim.optimize.evaluators import SerialEvaluator
    from xsim.optimize.objectives import Evaluation, RolloutsRaised, raised_evaluation
    from xsim.studies.softrigid import replay_pours

    problem = Problem("mujoco", "bowl-small", "10-balls", objective="analytic")
    best = Evaluation(theta=list(problem.seed_theta()), loss=-0.5, scooped=5, n_particles=10).as_dict()

    class Replays(SerialEvaluator):
        """Scores ``scooped`` per pair; the pair at ``lost`` raises as a lost device does."""

        def __init__(self, scooped, lost=None):
            self.scooped, self.lost, self.asked = scooped, lost, 0

        def evaluate_pairs(self, pairs):
            self.asked += len(pairs)
            return [raised_evaluation(t, RuntimeError("CUDA error 700: an illegal memory access")) if i == self.lost
                    else Evaluation(theta=list(t), loss=-0.4, scooped=self.scooped, n_particles=10)
                    for i, (_, t) in enumerate(pairs)]

    with pytest.raises(RolloutsRaised, match=r"1 of 3 rollouts raised and are not counted.*pour 2: RuntimeError: "
                                             r"CUDA error 700"):
        replay_pours(problem, best, 4, Replays(4, lost=1), tmp_path)  # pours 1, 2, 3 asked: 2 is lost
    assert sorted(json.loads((tmp_path / "pours.json").read_text())["pours"], key=int) == ["0", "1", "3"]
    again = Replays(3)
    doc = replay_pours(problem, best, 4, again, tmp_path)
    assert again.asked == 1 and [doc["pours"][k]["scooped"] for k in ("0", "1", "2", "3")] == [5, 4, 3, 4]
