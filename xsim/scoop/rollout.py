"""The scooping rollout, backend-neutral (only the ``Simulation`` protocol): one world, or a batch
of worlds in lock-step.

Phases (simulated time; every number is a module constant or a ``ScoopConfig`` field):

1. **Roll and settle.** The hand rolls to its bucket at the roll pose (apex
   ``media.ROLL_CLEARANCE_M`` above the rim, over the container centre, opening up), by the shared
   staged schedule (``xsim.roll.roll_to_rest``: ``stage_s`` per stage, then ``settle_s``).
   The particles are released at the start of the roll, from a seeded loose pour above the
   floor, and settle in the container during the same time (the settling phase: 0.9 s at bucket
   20, 1.7 s at 60). The state after this phase is cached per (backend, scene without its
   trajectory, settings) with ``get_state``/``set_state`` inside the process, so repeated
   rollouts (an optimiser) pay for it once.
2. **Approach.** A straight line from the roll pose to the first waypoint's pose.
3. **Waypoints.** Piecewise-linear between waypoints at ``trajectory.speed`` (m/s), pitch
   interpolated linearly; a segment takes at least ``|d pitch| / max_pitch_rate``.
4. **Lift.** Straight up from the last waypoint until the apex is ``lift_clearance_m`` above
   the rim, levelling the hand (pitch -> 0) on the way (``lift_levels``; else it keeps the last
   waypoint's pitch); then ``hold_s`` so that anything
   falling lands before counting.

The hand pose is commanded every ``control_dt`` (5 ms) through ``set_hand_pose``.

The hand's pose along the path is ``xsim.scoop.pose``'s; what is counted and scored at the end
is ``xsim.scoop.scoring``'s; the rolled-hand cache of phase 1 is ``xsim.scoop.roll_cache``; in
which of these phases each particle's outcome was decided (``roll_and_settle``, ``approach``,
``waypoints``, ``lift``, ``hold``: phase 4 split at the lift pose) is ``xsim.scoop.fates``'s.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict
from typing import Any

import numpy as np

from ..backends.base import Simulation, get_backend
from ..metrics import SheetCrossings, SpoonCrossings
from ..scene import Scene, SceneError, TrajectorySpec
from .clearance import container_surface, mount_clearance
from .config import ScoopConfig, ScoopResult
from .fates import ParticleFates, outcome_codes, phase_end_steps
from .pose import Keyframe, commanded_poses, plan_motions
from .roll_cache import cache_key, roll_side_by_side, rolled_hand
from .scoring import classify_particles, classify_positions, counts_in_grams, scoop_loss, scoop_verdict
from .trajectory import seed_trajectory

__all__ = ["run_scoop", "run_scoop_batch", "scoop", "observe_worlds", "observe_worlds_device", "count_due", "forked_observers",
           "SHEET_LOST_M", "PARTICLE_LOST_M"]

# A sheet vertex farther than this from the container (its centre at rim height) during the motion:
# the scoop blew up. Not the roll's BLOWUP_DISPLACEMENT_M (xsim.roll: 0.2 m from a vertex's own
# start, with the hand still): the moving hand carries the sheet farther than that from its start.
SHEET_LOST_M = 1.0
# A particle may leave the container and roll on across the table (no rolling resistance in the
# engines): that is overflow, not a blow-up (measured: MuJoCo balls knocked out of bowl-small
# rolled 1 m in 1.2 s at table height). Only a particle this far away counts as a blow-up.
PARTICLE_LOST_M = 10.0


def observation_limits() -> dict:
    """What a device observation takes from the scoop (``Batch.device_observation``): the blow-up
    distances, where the mount's clearance is exact, and the containers' sampled surfaces."""
    from .clearance import MOUNT_CLEARANCE_EXACT_M, container_surface

    return {"sheet_lost_m": SHEET_LOST_M, "particle_lost_m": PARTICLE_LOST_M,
            "exact_within_m": MOUNT_CLEARANCE_EXACT_M, "surface": container_surface}


def _crossings(scene: Scene):
    """A fresh reader of which particles pass through the scene's hand (``xsim.metrics``)."""
    r = scene.balls.diameter / 2
    return SpoonCrossings(scene.spoon_model(), r) if scene.hand.model == "spoon" else SheetCrossings(scene.hand_model(), r)


def _check_scoop_scene(scene: Scene) -> None:
    if scene.trajectory is None or scene.container is None or scene.balls is None:
        raise SceneError("a scoop needs a scene with a container, particles and a trajectory")
    if scene.hand.model == "sheet" and not scene.hand.grip:
        raise SceneError("a scoop needs hand.grip = true (the mount holds the moving cone)")


class WorldMotion:
    """One world's phases 2-4: its timed poses, and what is measured at each control step.

    ``begin(sim)`` reads the state at the motion's start; ``pose(k)`` is the hand pose commanded
    at control step k (1-based); ``observe(k, sim)`` checks the state after that step (finite, no
    blow-up, mount clearance, waypoint arrivals, each particle's outcome so far:
    ``xsim.scoop.fates``); once ``done`` (the last control step observed or a failure),
    ``result`` counts and scores.
    The single rollout and the batched one share this, so a world in a batch is measured
    exactly as it is alone."""

    def __init__(self, scene: Scene, config: ScoopConfig, dt: float, roll: dict, plan: tuple | None = None,
                 crossings=None):
        """``plan``: (``Plans``, row) holding this motion's keyframes (``many`` plans a batch's
        together), else planned here; ``crossings``: a fresh reader of the hand's crossings
        (``many`` copies one per hand), else made here."""
        self.scene, self.config, self.roll = scene, config, roll
        self.plans, self.row = plan if plan is not None else (plan_motions([scene], config), 0)
        rows = self.plans.rows(self.row)
        times = self.plans.t[rows]
        self.n_wp = len(scene.trajectory.waypoints)
        self.chunk = max(1, int(round(config.control_dt / dt)))
        self.control_dt = self.chunk * dt
        self.t_end = times[-1] + config.hold_s
        self.arrival_p = self.plans.p[rows][1:-1]  # (n_wp, 3) the apex at each waypoint's keyframe
        self.arrival_steps = dict(zip(np.rint(times[1:-1] / self.control_dt).astype(int).tolist(), range(self.n_wp)))
        self.n_control = int(np.ceil(self.t_end / self.control_dt))
        self.reached = np.zeros(self.n_wp, bool)
        self.apex_error = np.full(self.n_wp, np.nan)
        self.min_clear, self.first_hit = np.inf, None
        self.failure = roll["failure"] if not roll["stable"] else None
        self.centre = np.array([0.0, 0.0, scene.container_model().height])
        self.steps_observed = 0
        self._device_step = 0  # the last control step observed on the device without a failure
        self.crossings = crossings if crossings is not None else _crossings(scene)
        self.fates = ParticleFates(phase_end_steps(times, self.control_dt, self.n_control), self.control_dt)
        self.final: dict | None = None  # masks, particle positions, diagnostics at the end

    @classmethod
    def many(cls, scenes: list[Scene], config: ScoopConfig, dt: float, rolls: list[dict]) -> list["WorldMotion"]:
        """One motion per world of a batch, planned together (``plan_motions``: the numbers each
        would plan alone), the crossings reader made once per hand."""
        plans = plan_motions(scenes, config)
        readers: dict[str, object] = {}
        motions = []
        for j, (sc, roll) in enumerate(zip(scenes, rolls)):
            key = f"{sc.hand.model_dump_json()}|{sc.balls.diameter!r}"
            if key not in readers:
                readers[key] = _crossings(sc)
            motions.append(cls(sc, config, dt, roll, plan=(plans, j), crossings=copy.copy(readers[key])))
        return motions

    @property
    def frames(self) -> list[Keyframe]:
        """The motion's timed keyframes (``plan_motion``'s)."""
        return self.plans.frames(self.row)

    def pose(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose commanded at control step k (1 .. n_control: a world is done at its last)."""
        R, p = self.plans.poses(np.array([k * self.control_dt]), np.array([self.row]))
        return R[0], p[0]

    @property
    def done(self) -> bool:
        return self.final is not None

    def begin(self, sim: Simulation) -> None:
        """Read each particle's outcome at the start of the motion (control step 0), before any
        ``observe`` or ``finish``."""
        self.fates.update(0, outcome_codes(classify_particles(sim, self.config, self.crossings.through)))

    def observe(self, k: int, sim: Simulation, finish: bool = True) -> None:
        """Check and measure the state after control step k; ``finish``: count at once if this was
        the last step or a failure (else ``due`` says so and the caller calls ``finish``)."""
        self.steps_observed = k
        x, parts = sim.sheet_vertices(), sim.particles()
        finite = bool(np.isfinite(x).all() and np.isfinite(parts).all())
        far = np.linalg.norm(x - self.centre, axis=1).max() if finite else np.nan
        lost = np.linalg.norm(parts - self.centre, axis=1).max() if finite and len(parts) else 0.0
        self._check_state(k, finite, far, lost)
        if self.failure is None:
            if self.fates.step < 0:
                raise RuntimeError("WorldMotion.begin(sim) must read the motion's start before observe")
            parts_hand = sim.world_to_hand(parts)
            self.crossings.update(sim.sheet_in_hand_frame(), parts_hand)
            self.fates.update(k, outcome_codes(classify_positions(self.scene, parts, parts_hand, self.config,
                                                                  self.crossings.through)))
            # the running minimum bounds the search: a closer pose is found exactly, and so is a first
            # hit (before one, min_clear >= collision_dist_m)
            clear = mount_clearance(sim, below=self.min_clear)
            self.min_clear = min(self.min_clear, clear)
            if self.first_hit is None and clear < self.config.collision_dist_m:
                self.first_hit = k * self.control_dt
            self._arrival(k, sim.apex_position())
        if finish and self.due:
            self.finish(sim)

    def _check_state(self, k: int, finite: bool, far: float, lost: float) -> None:
        """The failure, if any, of the state after control step k: not ``finite``, or the farthest
        sheet vertex (``far``) or particle (``lost``) from the container's centre too far."""
        if not finite:
            self.failure = f"non-finite state at t = {k * self.control_dt:.3f} s of the motion"
        elif far > SHEET_LOST_M:
            self.failure = f"blow-up at t = {k * self.control_dt:.3f} s: a sheet vertex {far:.2f} m from the container"
        elif lost > PARTICLE_LOST_M:
            self.failure = f"blow-up at t = {k * self.control_dt:.3f} s: a particle {lost:.1f} m from the container"

    def _arrival(self, k: int, apex: np.ndarray) -> None:
        i = self.arrival_steps.get(k)
        if i is not None:
            self.apex_error[i] = float(np.linalg.norm(np.asarray(apex, float) - self.arrival_p[i]))
            self.reached[i] = self.apex_error[i] <= self.config.unreached_tol_m

    def observe_device(self, k: int, row) -> None:
        """``observe`` from the device's reading of control step k (a row of
        ``xsim.backends.warp.observe.DeviceObservation``'s summary, in its ``SUMMARY`` order):
        the state check, the mount's clearance (``mount_clearance``'s where it is under the
        running minimum, else inf) and the apex here; the crossings and fates stay on the device
        until ``adopt_device`` (the world is then counted)."""
        nonfinite, far, lost, clear, ax, ay, az = row[:7]
        self.steps_observed = k
        self._check_state(k, nonfinite == 0.0, far, lost)
        if self.failure is not None:
            return
        self._device_step = k
        self.min_clear = min(self.min_clear, clear)
        if self.first_hit is None and clear < self.config.collision_dist_m:
            self.first_hit = k * self.control_dt
        if k in self.arrival_steps:
            self._arrival(k, np.array([ax, ay, az]))

    def adopt_device(self, state: dict) -> None:
        """Take the device's crossings and fates of this world (``DeviceObservation.world_states``)."""
        c, f = self.crossings, self.fates
        c.side, c.anchor = state["side"].astype(np.int8), state["anchor"].astype(float)
        c.through, c.samples = state["through"].astype(bool), int(state["samples"])
        f.outcome, f.decided_step = state["outcome"].astype(int), state["decided"].astype(int)
        f.step = max(f.step, self._device_step)

    _OBSERVED = ("steps_observed", "failure", "crossings", "fates", "min_clear", "first_hit", "reached", "apex_error")

    def observed_state(self) -> dict:
        """What ``observe`` has measured so far (to move a world's measurement between processes)."""
        return {k: getattr(self, k) for k in self._OBSERVED}

    def adopt(self, state: dict) -> None:
        for k in self._OBSERVED:
            setattr(self, k, state[k])

    @property
    def due(self) -> bool:
        """Observed to its last control step or to a failure, and not yet counted."""
        return self.final is None and (self.failure is not None or self.steps_observed >= self.n_control)

    def finish(self, sim: Simulation) -> None:
        parts = sim.particles()
        masks = classify_particles(sim, self.config, self.crossings.through)
        # the counted outcome is the last one read (the same positions after the last step; after a
        # failure, what the count makes of the failed state, decided at the failing step)
        if self.fates.step < 0:
            raise RuntimeError("WorldMotion.begin(sim) must read the motion's start before finish")
        self.fates.update(self.steps_observed, outcome_codes(masks))
        self.final = {"masks": masks, "diag": sim.diagnostics(),
                      "particles_world": np.where(np.isfinite(parts), parts, np.nan).tolist()}

    def result(self, backend: str, media: str | None, sim: Simulation, *, wall_s: float, cpu_s: float,
               cached: bool, phase_wall_s: dict) -> ScoopResult:
        config, scene = self.config, self.scene
        counts = {k: int(v.sum()) for k, v in self.final["masks"].items()}
        n = scene.balls.count
        assert sum(counts.values()) == n
        collision = int(self.first_hit is not None)
        unreached = int(self.n_wp - self.reached.sum())
        diag = self.final["diag"]
        return ScoopResult(
            backend=backend, container=scene.container, media=media, **counts,
            **counts_in_grams(counts, scene.balls.mass), collision=collision,
            unreached=unreached,
            loss=scoop_loss(counts["scooped"], counts["overflow"], collision, unreached, n, self.n_wp, config.weights,
                       counts["through_sheet"]),
            verdict=scoop_verdict(self.failure, counts["through_sheet"]),
            n_particles=n, n_waypoints=self.n_wp, wall_s=wall_s, cpu_s=cpu_s,
            sim_s=float(self.roll["sim_s"]) + self.steps_observed * self.control_dt,
            settings=dict(sim.settings), roll_bucket_deg=scene.hand.roll_deg, seed=scene.balls.seed,
            stable=self.failure is None, failure=self.failure, roll_cached=cached, phase_wall_s=phase_wall_s,
            phase_counts=self.fates.phase_counts(), particle_fates=self.fates.records(),
            detail={
                "roll": self.roll,
                "motion_s": self.t_end,
                "control_dt": self.control_dt,
                "min_mount_clearance_mm": 1e3 * self.min_clear if np.isfinite(self.min_clear) else None,
                **({"spoon_lift_mm": [1e3 * float(p[2] - w[2]) - 1e3 * config.apex_offset_m
                                      for p, w in zip(self.arrival_p, scene.trajectory.waypoints)]}
                   if scene.hand.model == "spoon" else {}),
                "phase_ends_s": self.fates.phase_ends_s(),
                "first_collision_s": self.first_hit,
                "apex_error_mm": [None if np.isnan(e) else 1e3 * e for e in self.apex_error],
                "particles_world": self.final["particles_world"],
                "max_penetration_mm": 1e3 * diag.max_penetration,
                "sheet_crossing_samples": self.crossings.samples,
                "warnings": diag.warnings,
                "config": asdict(config),
                "definitions": "see xsim/scoop.py module docstring",
            },
            deviations=[asdict(d) for d in sim.deviations],
            hand_model=scene.hand.model,
        )


def run_scoop(backend: str, scene: Scene, config: ScoopConfig = ScoopConfig(), use_cache: bool = True,
              media: str | None = None, sim: Simulation | None = None, observer=None) -> ScoopResult:
    """Roll, settle, follow the scene's trajectory, lift; count and score (see module doc).

    ``sim``: a simulation of ``scene`` on ``backend``, built and not yet stepped, to run in
    (the caller reads its diagnostics afterwards); the roll cache is then not used.
    ``observer(t, sim, last=False)``: called at the motion's start (t = 0) and after each control
    step (t in s of the motion; ``last`` at the final one), e.g. ``xsim.scoop.frames.FrameRecorder``."""
    _check_scoop_scene(scene)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    sim, roll, cached, roll_wall = rolled_hand(backend, scene, use_cache and sim is None, sim)
    t_motion = time.perf_counter()
    motion = WorldMotion(scene, config, sim.dt, roll)
    motion.begin(sim)
    if motion.failure is not None:
        motion.finish(sim)
    k = 0
    if observer is not None:
        observer(0.0, sim, last=motion.done)
    while not motion.done:
        k += 1
        sim.set_hand_pose(*motion.pose(k))
        sim.step(motion.chunk)
        motion.observe(k, sim)
        if observer is not None:
            observer(k * motion.control_dt, sim, last=motion.done)
    return motion.result(backend, media, sim, wall_s=time.perf_counter() - t_start,
                         cpu_s=time.process_time() - cpu_start, cached=cached,
                         phase_wall_s={"roll_and_settle": roll_wall, "motion": time.perf_counter() - t_motion})


def observe_worlds(k: int, motions: list["WorldMotion"], views: list[Simulation], live: list[int],
                   observers=None) -> None:
    """The ``live`` worlds' observation after control step k, then each world that is due
    counted, in order; with ``observers`` (``xsim.scoop.observers.ForkedObservers``) the
    observation runs in their processes (in this one once they are ``broken``). (Threads did not
    pay: with a thread per core on a 2-core machine the observation of 40 worlds took the same
    63-75 ms per control step as with one; it holds the GIL.)"""
    due = observers.step(k) if observers is not None else None
    if due is not None:
        count_due(due, motions, views)
        return
    for w in live:
        motions[w].observe(k, views[w], finish=False)
    for w in live:
        if motions[w].due:
            motions[w].finish(views[w])


def observe_worlds_device(k: int, motions: list["WorldMotion"], views: list[Simulation], live: list[int],
                          batch, observation) -> None:
    """``observe_worlds`` on the device (``xsim.backends.warp.observe.DeviceObservation``): one
    launch sequence for every live world, (W, 8) + (W, 4) numbers back; a world that is due is
    counted with its per-particle state, copied once."""
    mask = np.zeros(len(motions), np.int32)
    mask[live] = 1
    summary, _ = observation.observe(k, batch._hand_R, batch._hand_p, mask)
    rows = summary.tolist()
    for w in live:
        motions[w].observe_device(k, rows[w])
    due = [w for w in live if motions[w].due]
    for w, state in observation.world_states(due).items():
        motions[w].adopt_device(state)
        motions[w].finish(views[w])


def count_due(due: list[tuple[int, dict]], motions: list["WorldMotion"], views: list[Simulation]) -> None:
    """Count the worlds that forked observers returned as due, with what they measured."""
    for w, state in due:
        motions[w].adopt(state)
        motions[w].finish(views[w])


def forked_observers(batch, motions: list["WorldMotion"], views: list[Simulation], workers: int):
    """``ForkedObservers`` of the batch's worlds when ``workers`` > 1 and the batch can hand its
    views a host copy of the positions; else None (observe in this process)."""
    if workers < 2 or not hasattr(batch, "use_host_positions"):
        return None
    from .observers import ForkedObservers

    for c in {v.scene.container for v in views}:
        container_surface(c)  # built once, before the fork, for every observer
    try:
        return ForkedObservers(batch, motions, views, workers)
    except (OSError, ValueError, RuntimeError) as err:  # e.g. no fork here: observe in this process
        import warnings

        warnings.warn(f"forked observers unavailable ({type(err).__name__}: {err}); observing in this process")
        return None


def run_scoop_batch(backend: str, scenes: list[Scene], config: ScoopConfig = ScoopConfig(),
                    media: str | None = None, use_cache: bool = True, observe_workers: int = 1,
                    observe_ahead: bool = True, observe: str | None = None, **overrides: Any) -> list[ScoopResult]:
    """``run_scoop`` for many scenes at once on a backend with the ``batch`` and ``snapshot``
    capabilities: one engine, one set of launches per step.

    Phase 1 is each scene's own single-world roll (cached per scene without its trajectory, as
    in ``run_scoop``; an optimiser's population shares a few roll buckets), with the backend's
    ``phase1_overrides`` (Warp's ``roll_device``), loaded into its world of one
    ``Backend.build(scenes)``. Phases 2-4 run in lock-step at the shared control
    step; a world is counted at its own last control step (``WorldMotion``), so every world is
    measured at the same moment as alone. A world that fails (non-finite, blow-up) is counted
    at the failure and then put back to its rolled state to idle there, finite.
    ``wall_s`` of each result is the batch's wall time divided by the number of worlds.
    Worlds differ from separate runs only by floating-point order (the same kernels; a test
    states the tolerance). ``observe_workers`` > 1: the per-step observation in that many forked
    processes (``xsim.scoop.observers``; at most one per world), with the same counts, and the
    engine's next control step meanwhile (``observe_ahead``; ``_lockstep_motions``).
    ``observe``: ``host`` (``WorldMotion.observe``: every position read every control step) or
    ``device`` (a batch with ``device_observation``, Warp's: the observation's kernels,
    ``xsim.backends.warp.observe``; the same crossings, counts, fates, clearance, collision and
    arrivals); None (the default): ``device`` where the batch observes every scene so, else
    ``host``. With ``device`` the observers are not forked (``observe_workers`` is the host's)."""
    if observe not in (None, "host", "device"):
        raise SceneError(f"observe {observe!r}; allowed: host, device")
    engine = get_backend(backend)
    engine.require("batch", "a batched scoop")
    engine.require("snapshot", "a batched scoop (it loads each world's rolled hand)")
    scenes = list(scenes)
    for sc in scenes:
        _check_scoop_scene(sc)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    phase1 = engine.phase1_overrides(scenes[0])  # e.g. Warp's rolls on the CPU for a batch on CUDA
    fresh = roll_side_by_side(backend, scenes, phase1, observe_workers) if use_cache else set()
    rolled = [rolled_hand(backend, sc, use_cache, overrides=phase1) for sc in scenes]
    unclaimed = set(fresh)
    for w, sc in enumerate(scenes):  # a roll made for this batch by a helper is no cached roll
        key = cache_key(backend, sc, phase1)
        if key in unclaimed:
            rolled[w] = (*rolled[w][:2], False, rolled[w][3])
            unclaimed.discard(key)
    roll_wall = time.perf_counter() - t_start
    # the batch runs with the scenes' own settings (e.g. float32 for ball scenes, as alone)
    own = {k: engine.settings_for(scenes[0])[k] for k in phase1}
    settings = {**rolled[0][0].settings, **own, **overrides}
    for w, r in enumerate(rolled):
        if {**r[0].settings, **own, **overrides} != settings:
            raise SceneError(f"batched scoops must share numerical settings; scene {w} differs")
    batch = engine.build(scenes, **settings)
    snapshots: dict[int, dict] = {}  # one per rolled simulation: the worlds of one bucket share it
    for sim, *_ in rolled:
        if id(sim) not in snapshots:
            snapshots[id(sim)] = sim.get_state()
    states = {w: snapshots[id(r[0])] for w, r in enumerate(rolled)}
    batch.load_worlds(states)
    t_motion = time.perf_counter()
    views = [batch.world(w) for w in range(len(scenes))]
    for v, r in zip(views, rolled):
        v.deviations = list(r[0].deviations)
    motions = WorldMotion.many(scenes, config, batch.dt, [r[1] for r in rolled])
    for m, v in zip(motions, views):
        m.begin(v)
        if m.failure is not None:
            m.finish(v)
    observation = None
    if observe == "device" and not hasattr(batch, "device_observation"):
        raise SceneError(f"observe 'device': the {backend} backend has no device observation; use 'host'")
    if observe != "host" and hasattr(batch, "device_observation"):
        try:
            observation = batch.device_observation(config, **observation_limits())
        except ValueError as err:  # a scene it does not observe (a spoon, a user mesh container)
            if observe == "device":
                raise SceneError(f"observe 'device': {err}; use 'host'") from None
    if observation is not None:
        observation.begin({w: m.fates.outcome for w, m in enumerate(motions) if not m.done})
    observers = None if observation is not None else forked_observers(batch, motions, views,
                                                                      min(int(observe_workers), len(scenes)))
    try:
        if observation is not None and not all(m.done for m in motions):
            _lockstep_device(batch, motions, views, states, observation)
        elif not all(m.done for m in motions):
            _lockstep_motions(batch, motions, views, states, observers, ahead=observe_ahead)
    finally:
        if observers is not None:
            observers.close()
    wall, cpu = time.perf_counter() - t_start, time.process_time() - cpu_start
    phases = {"roll_and_settle": roll_wall, "motion": time.perf_counter() - t_motion, "worlds": len(scenes)}
    return [m.result(backend, media, v, wall_s=wall / len(scenes), cpu_s=cpu / len(scenes), cached=r[2],
                     phase_wall_s=phases) for m, v, r in zip(motions, views, rolled)]


def _command(batch, motions: list["WorldMotion"], k: int) -> list[int]:
    """Control step k commanded to every live world and stepped; returns the live worlds."""
    live = [w for w, m in enumerate(motions) if not m.done]
    batch.set_hand_pose(*commanded_poses([motions[w] for w in live], k), worlds=live)
    batch.step(motions[0].chunk)
    return live


def _lockstep_device(batch, motions: list["WorldMotion"], views: list[Simulation], states: dict,
                     observation) -> None:
    """Phases 2-4 of a batch observed on the device: command, step, observe, count the due."""
    k = 0
    while not all(m.done for m in motions):
        k += 1
        live = _command(batch, motions, k)
        observe_worlds_device(k, motions, views, live, batch, observation)
        for w in live:
            if motions[w].failure is not None:  # idle at its rolled state from now on
                batch.load_worlds({w: states[w]})


def _lockstep_motions(batch, motions: list["WorldMotion"], views: list[Simulation], states: dict, observers,
                      ahead: bool = True) -> None:
    """Phases 2-4 of a batch: control step k commanded to every live world, stepped, observed.

    With forked ``observers`` and ``ahead``, the engine runs step k + 1 while they measure step
    k (from their own copy of step k's positions), except at a step where a world is due by
    its plan (its last). A world found failed at step k is due then too: the batch goes back to
    its snapshot of step k (taken before step k + 1), counts the failed world there, and steps
    on from step k as the serial loop does, so every world is measured at the same state."""
    def command(k: int) -> list[int]:
        return _command(batch, motions, k)

    k, live = 1, command(1)
    while True:
        if ahead and observers is not None and not observers.broken and all(motions[w].n_control > k for w in live):
            snapshot = batch.get_state()
            following: list[list[int]] = []
            due = observers.step(k, meanwhile=lambda: following.append(command(k + 1)))
            if due == [] and following:
                k, live = k + 1, following[0]
                continue
            batch.set_state(snapshot)  # a failure at step k, or observers gone: back to step k
            if due is None:
                observe_worlds(k, motions, views, live)
            else:
                count_due(due, motions, views)
        else:
            observe_worlds(k, motions, views, live, observers)
        for w in live:
            if motions[w].failure is not None:  # idle at its rolled state from now on
                batch.load_worlds({w: states[w]})
        if all(m.done for m in motions):
            return
        k, live = k + 1, command(k + 1)


def scoop(backend: str, container: str, media: str, trajectory: TrajectorySpec | None = None,
          roll_deg: float | None = None, seed: int = 0, config: ScoopConfig = ScoopConfig(),
          settings: dict | None = None, use_cache: bool = True, hand_model: str = "sheet",
          observer=None) -> ScoopResult:
    """One scoop: the seed trajectory (perception -> trajectory) unless ``trajectory`` is given;
    ``roll_deg`` defaults to the trajectory's bucket (the container's angle_initial).
    ``hand_model``: ``sheet`` (the SCU-Hand) or ``spoon`` (the rigid spoon of the cone's size)."""
    from ..containers import angle_initial_deg, get_container
    from ..hand_models import roll_bucket
    from ..containers import CONTAINERS
    from .media import scoop_scene

    if container not in CONTAINERS:
        raise SceneError(f"unknown container {container!r}; allowed: {', '.join(CONTAINERS)}")
    if trajectory is None:
        traj, trajectory = seed_trajectory(container)
        roll = traj.roll_bucket_deg if roll_deg is None else roll_deg
    else:
        dangle = trajectory.params[4] if trajectory.params and len(trajectory.params) == 5 else 0.0
        roll = roll_bucket(angle_initial_deg(get_container(container)), dangle) if roll_deg is None else roll_deg
    scene = scoop_scene(container, media, trajectory, seed=seed, roll_deg=roll, settings=settings,
                        hand_model=hand_model)
    return run_scoop(backend, scene, config, use_cache=use_cache, media=media, observer=observer)
