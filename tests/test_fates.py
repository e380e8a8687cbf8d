"""Claims about where each particle's fate is decided (``xsim.scoop.fates``): the phase of the last
change of its outcome, and a per-phase table that sums to the counts, on a scripted simulation
(no engine) driven through the rollout's own ``WorldMotion``."""

import pickle
from types import SimpleNamespace

import numpy as np
import pytest

import xsim.scoop.rollout as rollout
from xsim.scene import TrajectorySpec
from xsim.scoop.config import COUNT_KEYS, ScoopConfig
from xsim.scoop.fates import PHASES, ParticleFates, phase_end_steps


def test_a_fate_is_decided_at_the_last_change_of_the_outcome_and_the_table_sums_to_the_outcomes():
    fates = ParticleFates((3, 6, 8, 10), control_dt=0.01)
    history = {0: [1, 2, 0], 2: [2, 2, 0], 4: [1, 2, 0], 7: [1, 2, 0], 9: [1, 2, 3]}
    for k in range(11):
        fates.update(k, history[max(s for s in history if s <= k)])
    # particle 0 changed last at step 4 (waypoints), 1 never (the settled state), 2 at step 9 (hold)
    assert [r["phase"] for r in fates.records()] == ["waypoints", "roll_and_settle", "hold"]
    assert [r["decided_s"] for r in fates.records()] == pytest.approx([0.04, 0.0, 0.09])
    table = fates.phase_counts()
    assert list(table) == list(PHASES) and all(list(row) == list(COUNT_KEYS) for row in table.values())
    assert table["waypoints"]["overflow"] == table["roll_and_settle"]["remaining"] == table["hold"]["through_sheet"] == 1
    assert sum(sum(row.values()) for row in table.values()) == 3


def test_control_steps_belong_to_the_phase_that_ends_at_or_after_them():
    fates = ParticleFates((3, 6, 8, 10), control_dt=0.005)
    assert [PHASES[fates.phase_of_step(k)] for k in (0, 1, 3, 4, 6, 7, 8, 9, 10)] == [
        "roll_and_settle", "approach", "approach", "waypoints", "waypoints", "lift", "lift", "hold", "hold"]
    with pytest.raises(ValueError, match="non-decreasing"):
        ParticleFates((3, 2, 8, 10), 0.005)


def _scene():
    from xsim.scoop.media import scoop_scene

    spec = TrajectorySpec(waypoints=[(0, 0.03, 0.03), (0, 0.0, 0.01), (0, -0.03, 0.03)], pitch_rad=[0, 0, 0],
                          speed=0.1)
    return scoop_scene("bowl-medium", "10-balls", spec)


def test_phases_end_at_the_steps_where_the_waypoints_are_read_and_the_lift_pose_is_reached():
    scene, cfg = _scene(), ScoopConfig()
    motion = rollout.WorldMotion(scene, cfg, cfg.control_dt, {"failure": None, "stable": True, "sim_s": 1.0})
    ends = motion.fates.phase_ends
    # the approach ends where the first waypoint is read for ``unreached``, the waypoints where the last is
    assert (ends[0], ends[1]) == (min(motion.arrival_steps), max(motion.arrival_steps))
    assert motion.arrival_steps[ends[0]] == 0 and motion.arrival_steps[ends[1]] == motion.n_wp - 1
    t_lift = motion.frames[-1].t
    assert abs(ends[2] * motion.control_dt - t_lift) <= motion.control_dt / 2 + 1e-12
    assert ends[3] == motion.n_control
    assert cfg.hold_s - 1e-9 <= (ends[3] - ends[2]) * motion.control_dt <= cfg.hold_s + motion.control_dt + 1e-9


class _Crossings:
    """Sheet crossings scripted by step: ``through`` from step ``at`` on for the particles ``who``."""

    def __init__(self, n, who, at):
        self.n, self.who, self.at, self.samples, self.k = n, who, at, 0, 0
        self.through = np.zeros(n, bool)

    def update(self, sheet, points):
        self.samples += 1
        self.through = np.zeros(self.n, bool)
        if self.samples >= self.at:
            self.through[self.who] = True
        return self.through


class _ScriptedSim:
    """A simulation whose particles sit where ``where(k)`` says after control step k; the hand
    follows its commanded pose exactly."""

    def __init__(self, scene, where):
        self.scene, self.where, self.k = scene, where, 0
        self.settings, self.deviations = {}, []
        self._R, self._p = scene.hand_rotation(), np.asarray(scene.hand.position, float)

    def set_hand_pose(self, R, p):
        self._R, self._p = np.asarray(R), np.asarray(p)

    def step(self, n):
        self.k += 1

    def world_to_hand(self, x):
        return (np.asarray(x) - self._p) @ self._R

    def hand_to_world(self, x):
        return np.asarray(x) @ self._R.T + self._p

    def particles(self):
        return self.where(self.k, self)

    def sheet_vertices(self):
        return np.tile(self._p, (4, 1))

    def sheet_in_hand_frame(self):
        return self.world_to_hand(self.sheet_vertices())

    def apex_position(self):
        return self._p

    def diagnostics(self):
        return SimpleNamespace(max_penetration=0.0, warnings=[])


def _scripted_run(monkeypatch, nan_after=None):
    """The rollout's loop over a scripted simulation: particles in the bowl (remaining), on the
    table (overflow), in the lifted hand (scooped), one through the sheet; see the expectations.
    ``nan_after``: particle 7 non-finite from this many steps after the first waypoint's."""
    monkeypatch.setattr(rollout, "mount_clearance", lambda sim, below=np.inf: 1.0)
    scene, cfg = _scene(), ScoopConfig()
    motion = rollout.WorldMotion(scene, cfg, cfg.control_dt, {"failure": None, "stable": True, "sim_s": 1.0})
    e = motion.fates.phase_ends
    floor = np.array([0.0, 0.0, scene.container_model().base_thickness + scene.balls.diameter / 2])
    table = np.array([0.3, 0.0, scene.balls.diameter / 2])
    in_hand = np.array([0.0, 0.0, scene.hand_opening().depth / 2])  # hand frame

    def where(k, sim):
        x = np.tile(floor, (10, 1)) + np.arange(10)[:, None] * [0.004, 0.0, 0.0]
        x[5] = table  # spilled before the motion
        if 2 <= k < 4 or k >= e[0] + 3:
            x[1] = table  # out and back in the approach, out for good in the waypoints
        if k >= e[2]:
            x[2] = sim.hand_to_world(in_hand)  # into the hand at the lift pose
        if e[2] <= k < e[2] + 5:
            x[3] = sim.hand_to_world(in_hand) + [0.0, 0.0, 0.001]  # picked up, dropped in the hold
        if nan_after is not None and k >= e[0] + nan_after:
            x[7] = np.nan
        return x

    sim = _ScriptedSim(scene, where)
    motion.crossings = _Crossings(10, [4], at=e[0] + 1)  # through the sheet at the first waypoints step
    motion.begin(sim)
    k = 0
    while not motion.done:
        k += 1
        sim.set_hand_pose(*motion.pose(k))
        sim.step(1)
        motion.observe(k, sim, finish=False)
        state = pickle.loads(pickle.dumps(motion.observed_state()))  # as a forked observer hands it over
        if motion.due:
            motion.finish(sim)
    return motion, sim, state, e


def test_each_particle_is_decided_in_the_phase_of_its_last_change_and_the_phases_sum_to_the_counts(monkeypatch):
    motion, sim, _, e = _scripted_run(monkeypatch)
    r = motion.result("scripted", "10-balls", sim, wall_s=0.0, cpu_s=0.0, cached=False, phase_wall_s={})
    fates = r.particle_fates
    expected = {0: ("remaining", "roll_and_settle", 0), 1: ("overflow", "waypoints", e[0] + 3),
                2: ("scooped", "lift", e[2]), 3: ("remaining", "hold", e[2] + 5),
                4: ("through_sheet", "waypoints", e[0] + 1), 5: ("overflow", "roll_and_settle", 0)}
    for i, (outcome, phase, step) in expected.items():
        assert (fates[i]["outcome"], fates[i]["phase"]) == (outcome, phase), i
        assert fates[i]["decided_s"] == pytest.approx(step * motion.control_dt), i
    assert (r.scooped, r.overflow, r.remaining, r.through_sheet) == (1, 2, 6, 1)
    for outcome in COUNT_KEYS:
        assert sum(row[outcome] for row in r.phase_counts.values()) == getattr(r, outcome), outcome
    assert r.phase_counts["hold"] == {"scooped": 0, "overflow": 0, "remaining": 1, "through_sheet": 0}
    for outcome in COUNT_KEYS:  # each record's outcome is the counted one
        assert [f["outcome"] == outcome for f in fates] == motion.final["masks"][outcome].tolist(), outcome


def test_a_world_counted_from_a_handed_over_state_has_the_same_fates(monkeypatch):
    motion, sim, state, _ = _scripted_run(monkeypatch)
    other = rollout.WorldMotion(motion.scene, motion.config, motion.control_dt, motion.roll)
    other.adopt(state)
    other.finish(sim)
    a = motion.result("scripted", None, sim, wall_s=0.0, cpu_s=0.0, cached=False, phase_wall_s={})
    b = other.result("scripted", None, sim, wall_s=0.0, cpu_s=0.0, cached=False, phase_wall_s={})
    assert a.particle_fates == b.particle_fates and a.phase_counts == b.phase_counts


def test_a_particle_lost_in_a_failure_is_decided_at_the_failing_step(monkeypatch):
    motion, sim, _, e = _scripted_run(monkeypatch, nan_after=10)
    at = e[0] + 10
    assert at <= e[1]
    r = motion.result("scripted", None, sim, wall_s=0.0, cpu_s=0.0, cached=False, phase_wall_s={})
    assert r.failure.startswith("non-finite") and motion.steps_observed == at
    assert r.particle_fates[7] == {"outcome": "overflow", "phase": "waypoints", "decided_s": at * motion.control_dt}
    for outcome in COUNT_KEYS:
        assert sum(row[outcome] for row in r.phase_counts.values()) == getattr(r, outcome), outcome


def test_observing_before_the_start_was_read_is_an_error(monkeypatch):
    monkeypatch.setattr(rollout, "mount_clearance", lambda sim, below=np.inf: 1.0)
    scene, cfg = _scene(), ScoopConfig()
    motion = rollout.WorldMotion(scene, cfg, cfg.control_dt, {"failure": None, "stable": True, "sim_s": 1.0})
    sim = _ScriptedSim(scene, lambda k, s: np.zeros((10, 3)))
    with pytest.raises(RuntimeError, match="begin"):
        motion.observe(1, sim)
