"""Claims about the lock-step evaluator: several optimisations, one batch of candidates per round,
each optimisation ending exactly where it ends alone; and the grouping of scoop candidates into
batches of worlds (one per batch key, several containers in one)."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from _harness import xsim
from xsim.optimize import evaluators, objectives
from xsim.optimize.evaluators import LockstepEvaluator
from xsim.optimize.objectives import AnalyticObjective, ScoopObjective, safe_call
from xsim.scoop.trajectory import trajectory_of

LO, HI = (0.0,) * 5, (1.0,) * 5


def _party(ev: LockstepEvaluator, objective, thetas_per_round, out: list, index: int):
    try:
        out[index] = [ev.evaluate(objective, thetas) for thetas in thetas_per_round]
    finally:
        ev.leave()


def test_every_running_party_asks_before_a_round_runs_and_gets_its_own_results_back():
    ev = LockstepEvaluator()
    rng = np.random.default_rng(0)
    objectives = [AnalyticObjective(b, LO, HI) for b in ("mujoco", "warp", "pybullet")]
    # party 0 asks 3 times, party 1 twice, party 2 once: later rounds hold only those still running
    plans = [[rng.uniform(size=(4, 5)).tolist() for _ in range(n)] for n in (3, 2, 1)]
    out = [None] * 3
    ev.add_parties(3)
    threads = [threading.Thread(target=_party, args=(ev, o, p, out, i)) for i, (o, p) in enumerate(zip(objectives, plans))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not any(t.is_alive() for t in threads), "a party is still waiting: the round never ran"
    assert ev.rounds == [12, 8, 4]
    for o, plan, got in zip(objectives, plans, out):
        for thetas, evals in zip(plan, got):
            assert [e.loss for e in evals] == [safe_call(o, t).loss for t in thetas]


def test_an_error_in_a_round_reaches_every_party_of_it_and_nobody_hangs(monkeypatch):
    def boom(pairs, observe_workers=1):
        raise RuntimeError("engine lost")

    monkeypatch.setattr(evaluators, "_run_pairs", boom)
    ev = LockstepEvaluator()
    errors = []

    def party():
        try:
            ev.evaluate(AnalyticObjective("mujoco", LO, HI), [[0.5] * 5])
        except RuntimeError as err:
            errors.append(str(err))
        finally:
            ev.leave()

    ev.add_parties(2)
    threads = [threading.Thread(target=party) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert errors == ["engine lost", "engine lost"]


def test_scoop_candidates_of_two_containers_share_one_batch_and_another_hand_gets_its_own(monkeypatch):
    calls = []

    def fake_batch(backend, scenes, config=None, media=None, observe_workers=1):
        calls.append((backend, [s.container for s in scenes], {s.hand.model for s in scenes}))
        return [RuntimeError("not run") for _ in scenes]

    monkeypatch.setattr(objectives, "scoop_batch", fake_batch)
    sheet_a = ScoopObjective("warp", "bowl-medium", "10-balls")
    sheet_b = ScoopObjective("warp", "square-medium", "10-balls", media_seed=3)
    spoon = ScoopObjective("warp", "bowl-medium", "10-balls", hand="spoon")
    seed = trajectory_of("bowl-medium", None).theta.tolist()
    seed_b = trajectory_of("square-medium", None).theta.tolist()
    evs = objectives.scoop_pairs([(sheet_a, seed), (spoon, seed), (sheet_b, seed_b), (sheet_a, seed)])
    assert len(calls) == 2
    by_hand = {next(iter(h)): cs for _, cs, h in calls}
    assert by_hand == {"sheet": ["bowl-medium", "square-medium", "bowl-medium"], "spoon": ["bowl-medium"]}
    assert all(e.penalised and "not run" in e.failure for e in evs)  # each world's own error, penalised


def test_a_theta_whose_scene_cannot_be_built_is_penalised_alone(monkeypatch):
    monkeypatch.setattr(objectives, "scoop_batch", lambda backend, scenes, config=None, media=None, observe_workers=1:
                        [RuntimeError("ran") for _ in scenes])
    obj = ScoopObjective("warp", "bowl-medium", "10-balls")
    seed = trajectory_of("bowl-medium", None).theta.tolist()
    evs = objectives.scoop_pairs([(obj, [0.1, 0.1]), (obj, seed)])  # two values: no trajectory
    assert evs[0].penalised and "theta must hold 5 values" in evs[0].failure
    assert evs[1].penalised and "ran" in evs[1].failure


COMMON = ("--objective", "analytic", "--popsize", "3", "--generations", "3", "--backends", "mujoco",
          "--container", "bowl-medium", "--container", "plate-small")


def test_softrigid_in_lockstep_ends_every_cell_where_it_ends_alone(tmp_path):
    alone, together = tmp_path / "alone", tmp_path / "together"
    r = xsim("softrigid", *COMMON, "--executor", "serial", "--out", str(alone))
    assert r.returncode == 0, r.stderr
    r = xsim("softrigid", *COMMON, "--executor", "lockstep", "--workers", "2", "--out", str(together))
    assert r.returncode == 0, r.stderr
    for c in ("bowl-medium", "plate-small"):
        for hand in ("sheet", "spoon"):
            a, b = (json.loads((f / "mujoco" / c / hand / "result.json").read_text()) for f in (alone, together))
            assert a["best"]["theta"] == b["best"]["theta"] and a["best_loss"] == b["best_loss"]
            assert [h["best_loss"] for h in a["history"]] == [h["best_loss"] for h in b["history"]]
            assert b["executor"]["executor"] == "lockstep"
    executor = json.loads((together / "mujoco" / "bowl-medium" / "sheet" / "result.json").read_text())["executor"]
    assert executor["largest_round"] == 4 * 3  # four cells' populations in one round
    assert executor["observe_workers"] == 2  # --workers: each batch's forked observers


def test_cells_in_lockstep_keep_room_for_all_their_rolled_hands(tmp_path):
    import xsim.scoop.roll_cache as roll_cache
    from xsim.optimize.problem import Budget
    from xsim.studies.softrigid import ROLL_BUCKETS_PER_CELL, run_soft_vs_rigid

    cells = [("mujoco", c, h) for c in ("bowl-medium", "bowl-big", "plate-big") for h in ("sheet", "spoon")]
    run_soft_vs_rigid(["mujoco"], tmp_path, only=cells, budget=Budget(popsize=2, generations=1),
                      evaluator=LockstepEvaluator(), objective="analytic")
    # six cells each visit a few roll buckets: with the default 32 they would evict each other's
    assert roll_cache._ROLL_CACHE_SIZE >= ROLL_BUCKETS_PER_CELL * len(cells) > 32


def test_an_interrupt_ends_cells_in_lockstep_at_once_though_their_round_still_runs():
    import _thread
    import signal
    import time

    from xsim.studies.softrigid import _in_lockstep

    # Ctrl-C's handler, also where the tests run as a background job (its SIGINT ignored, so
    # interrupt_main would deliver nothing)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    release = threading.Event()
    threading.Timer(0.5, _thread.interrupt_main).start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            _in_lockstep([(0,), (1,)], lambda i: release.wait(20.0), LockstepEvaluator(), lambda: None)
    finally:
        signal.signal(signal.SIGINT, old)
    assert time.perf_counter() - t0 < 5.0
    release.set()
