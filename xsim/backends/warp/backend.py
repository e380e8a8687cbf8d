"""The Warp backend: xsim's own XPBD cloth solver behind the shared backend protocol.

    sim = WarpBackend.build(roll_scene(60))                  # one world, CPU
    sim = WarpBackend.build(scene, device="cuda")            # or scene.settings["warp"]["device"]
    batch = WarpBackend.build_batch([scene_a, scene_b, ...]) # W worlds, one set of launches
    batch.set_roll_stage([3, 5, ...]); batch.step(100); batch.sheet_vertices()  # (W, N, 3)
    results = roll_to_rest(batch)                            # xsim.rollout: one RollResult per world

The sheet is exactly the abstract model of ``xsim.hand_models`` (the same k_s, k_b, masses,
damping); see ``xsim.backends.warp`` for the solver choice.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ...placement import grip_targets
from ...scene import Scene, SceneError
from ..base import MESH_LEVELS, Backend, BackendUnavailable, Batch, Deviation, Simulation

try:
    import warp as wp
except ImportError as err:  # pragma: no cover - the registry turns this into BackendUnavailable
    raise ImportError(f"warp-lang is not installed: {err}") from None

from ..spoon import RigidSpoonMixin
from .model import RigidHand, assemble, ranges
from .solver import Engine
from .step import THREADS_PER_WORLD

__all__ = ["WarpBackend", "WarpSimulation", "WarpBatchSimulation"]



class WarpBackend(Backend):
    name = "warp"
    CAPABILITIES = frozenset({
        "batch", "snapshot", "cuda",
        "gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "hand_motion",
        "particles", "particle_contact", "particle_sheet_contact", "friction", "table", "container_contact",
        "sheet_self_collision", "spoon",
    })

    SLOW_CLAIMS = frozenset({"cup"})  # float64 ball contacts on the CPU: minutes per cup
    # substeps 5: h = 0.2 ms instead of 0.1 ms
    FIDELITY_LEVELS = {**MESH_LEVELS, "coarse-substeps5": {**MESH_LEVELS["coarse"], "settings.warp.substeps": 5},
                       "substeps5": {"settings.warp.substeps": 5}}
    # None by measurement: on bowl-medium / 10 balls no cheaper level ranks the scoop losses like
    # faithful (xsim fidelity --backend warp, reports/fidelity/warp-n30/: Spearman rho well below
    # 0.8 for coarse and medium, and Warp's own noise floor, faithful at the next pour, is below it
    # too); a search on one drifts (the transfer study's Warp run). --cheap-level still picks one.
    DEFAULT_CHEAP_LEVEL = None
    NO_CHEAP_LEVEL = ("no level ranks the scoop losses like faithful (xsim fidelity --backend warp: Spearman "
                      "rho < 0.8 for coarse and medium); name one with --cheap-level to search on it anyway, "
                      "or use --fidelity faithful")

    @classmethod
    def version(cls) -> str:
        return f"warp-lang {wp.__version__}"

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            "dt": 1e-3,  # s, one protocol step
            "substeps": 10,  # XPBD substeps per step (h = dt / substeps = 100 us; see float32 note)
            "iterations": 2,  # constraint sweeps per substep
            "device": "cpu",  # "cpu", "cuda" or "cuda:N"
            # where a batched scoop's phase 1 runs (each roll bucket's one world, then loaded into
            # the batch on "device"): "same", or "cpu" (one world is launch-bound on a card)
            "roll_device": "same",
            "precision": "float64",  # of positions and all solver arithmetic; "float32" on request
            "conserve_angular_momentum": True,  # cancel XPBD's second-order spin error per constraint
            "graph": True,  # capture the step's launches as a graph and replay it
            # skip the container query where a precomputed distance grid puts a particle clear of the
            # wall (the same results; off: every particle queries the mesh at every iteration)
            "container_cull": True,
            # a container that is a solid of revolution: its cross-section ("section") or its
            # triangle mesh ("mesh") in the contact query (see the deviations)
            "container_query": "section",
            "threads_per_world": THREADS_PER_WORLD,  # CUDA block size of the one-launch step (the CPU runs 1)
            "link_close_speed": 0.2,  # m/s: a newly switched link closes its gap at most this fast
            "grip_ramp_s": 0.02,  # s: engage_grip moves ring 1 onto the ideal cone over this time
            "ball_speed_bound": 3.0,  # m/s: the ball neighbour lists' room for a step's travel (a faster ball's world lists again: the same contacts, more work)
            "table_height": 0.0,  # m, world z of the table plane (effect "table")
        }

    @classmethod
    def check_settings(cls, **settings) -> None:
        cls._validated({**cls.default_settings(), **settings})

    @classmethod
    def _validated(cls, settings: dict) -> dict:
        defaults = cls.default_settings()
        unknown = sorted(set(settings) - set(defaults))
        if unknown:
            raise SceneError(f"unknown warp setting '{unknown[0]}'; allowed: {', '.join(sorted(defaults))}")
        out = dict(settings)
        for key in ("dt", "link_close_speed", "grip_ramp_s", "ball_speed_bound"):
            if not float(out[key]) > 0:
                raise SceneError(f"warp setting '{key}'={out[key]!r}: must be > 0")
        for key in ("substeps", "iterations"):
            if int(out[key]) < 1:
                raise SceneError(f"warp setting '{key}'={out[key]!r}: must be >= 1")
        if out["container_query"] not in ("section", "mesh"):
            raise SceneError(f"warp setting 'container_query'={out['container_query']!r}: allowed section, mesh")
        device, roll = str(out["device"]), str(out["roll_device"])
        for what, name in (("device", device), ("roll device", roll)):
            if name.startswith("cuda") and wp.get_cuda_device_count() == 0:
                raise BackendUnavailable(f"warp {what} '{name}' asked for, but this machine has no CUDA device")
        if device != "cpu" and not device.startswith("cuda"):
            raise SceneError(f"warp setting 'device'={device!r}: use 'cpu', 'cuda' or 'cuda:N'")
        out["device"] = device
        if roll not in ("same", "cpu") and not roll.startswith("cuda"):
            raise SceneError(f"warp setting 'roll_device'={roll!r}: use 'same', 'cpu', 'cuda' or 'cuda:N'")
        if not 1 <= int(out["threads_per_world"]) <= 1024:
            raise SceneError(f"warp setting 'threads_per_world'={out['threads_per_world']!r}: use 1 to 1024")
        if out["precision"] not in ("float64", "float32"):
            raise SceneError(f"warp setting 'precision'={out['precision']!r}: use 'float64' or 'float32'")
        return out

    @classmethod
    def phase1_overrides(cls, scene: Scene) -> dict:
        settings = cls.settings_for(scene)
        roll = str(settings.get("roll_device", "same"))
        return {} if roll in ("same", str(settings["device"])) else {"device": roll}

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> "WarpSimulation":
        return WarpSimulation(scene, cls._validated(settings))

    @classmethod
    def _build_spoon(cls, scene: Scene, settings: dict) -> "WarpSpoonSimulation":
        return WarpSpoonSimulation(scene, cls._validated(settings))

    @classmethod
    def build_batch(cls, scenes: Sequence[Scene], **overrides: Any) -> "WarpBatchSimulation":
        """W worlds advanced together; every scene must ask for the same numerical settings."""
        scenes = list(scenes)
        if not scenes:
            raise SceneError("build_batch needs at least one scene")
        merged = None
        for k, scene in enumerate(scenes):
            cls.check_effects(scene)
            s = cls.settings_for(scene, **overrides)
            if merged is None:
                merged = s
            elif s != merged:
                diff = sorted(key for key in s if s[key] != merged.get(key))
                raise SceneError(f"batched worlds must share settings; scene {k} differs in '{diff[0]}'")
        for attr in ("stage_s", "settle_s", "hold_s"):
            if len({getattr(s, attr) for s in scenes}) > 1:
                raise SceneError(f"batched worlds must share '{attr}'")
        return WarpBatchSimulation(scenes, cls._validated(merged))


def _deviations(scene: Scene) -> list[Deviation]:
    out = []
    if scene.effects.sheet_damping and scene.hand.material.damping_s > 0:
        out.append(Deviation(
            what="damping matrix",
            asked="-damping_s K v with K the full elastic Hessian",
            used="K = sum k grad C grad C^T (Gauss-Newton part) along each spring and hinge",
            why="XPBD's damping form (Macklin et al. 2016, eq. 26); the geometric-stiffness term "
                "k C Hess(C) is left out of the damping only, not of the elastic forces",
        ))
    container = scene.container_model() if scene.effects.container_contact else None
    section = getattr(container, "section", lambda: None)() if container is not None else None
    if section is not None and (scene.settings or {}).get("warp", {}).get("container_query", "section") == "section":
        sagitta_um = 1e6 * float(section[:, 0].max()) * (1.0 - np.cos(np.pi / 256))
        out.append(Deviation(
            what="container",
            asked="the container's closed triangle mesh (256 chords around)",
            used=f"its cross-section revolved exactly: distances differ from the mesh's by at most {sagitta_um:.1f} um",
            why="a solid of revolution's distance is one 2-D polygon query, a mesh query walks its triangles "
                "(setting container_query = 'mesh' restores the mesh)",
        ))
    if scene.effects.particles:
        out.append(Deviation(
            what="balls",
            asked="rigid balls",
            used="point masses with a radius (no rotation): friction acts on their translation only",
            why="a position-based particle model; balls slide where rigid balls would roll",
        ))
    return out


class WarpBatchSimulation(Batch):
    """W independent worlds in one engine: one set of launches advances them all.

    Arrays come back per world: ``sheet_vertices()`` is (W, N, 3) (world frame, mesh order) when
    every world has the same mesh. ``world(k)`` is a protocol ``Simulation`` view of world k for
    metrics and diagnostics; step the batch, not the views.
    """

    backend = "warp"

    def __init__(self, scenes: list[Scene], settings: dict):
        self.scenes = scenes
        self.settings = settings
        self.model = assemble(scenes)
        self.engine = Engine(self.model, settings)
        self.steps_taken = 0
        self._views: dict[int, WarpSimulation] = {}
        self._grip_local: dict[int, np.ndarray] = {}  # world -> grip targets, hand frame
        self._holding = None  # ``_held``'s grouping of _grip_local (None: made anew at its next call)
        self._ramps: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = []
        self._hand_R = self.model.hand_R.copy()
        self._hand_p = self.model.hand_p.copy()
        self._view_parts: dict[tuple, list] = {}  # what views of alike scenes share (``world``)
        self._apex = self.model.particle_start + np.array([hand.mesh.apex for hand in self.model.hands], np.int64)
        for w, hand in enumerate(self.model.hands):
            if isinstance(hand, RigidHand):  # held at its hand-frame places from the start
                self._grip_local[w] = hand.grip_local
        index, goal = self._held(np.arange(self.n_worlds))
        self.engine.set_targets(np.concatenate([self._apex, index]), np.concatenate([self._hand_p, goal]), jump=True)

    # ---- bookkeeping -----------------------------------------------------------------------
    def _held(self, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows and world places of the grip vertices of the worlds ``ws`` that hold theirs: the
        hand-frame targets carried by each world's hand pose (the worlds of a hand at once)."""
        if self._holding is None:  # per hand: its holding worlds, grip vertices, targets (hand frame)
            by_hand: dict[int, list[int]] = {}
            for w in sorted(self._grip_local):
                by_hand.setdefault(id(self.model.hands[w]), []).append(w)
            self._holding = [(np.array(g), self.model.hands[g[0]].mount.grip, np.stack([self._grip_local[w] for w in g]))
                             for g in by_hand.values()]
        asked = np.zeros(self.n_worlds, bool)
        asked[ws] = True
        index, goal = [np.zeros(0, np.int64)], [np.zeros((0, 3))]
        for worlds, grip, local in self._holding:
            take = np.flatnonzero(asked[worlds])
            g = worlds[take]
            index.append((self.model.particle_start[g][:, None] + grip).ravel())
            goal.append((np.take(local, take, axis=0) @ self._hand_R[g].transpose(0, 2, 1)
                         + self._hand_p[g][:, None]).reshape(-1, 3))
        return np.concatenate(index), np.concatenate(goal)

    def _grip_index(self, w: int) -> np.ndarray:
        return int(self.model.particle_start[w]) + self.model.hands[w].mount.grip

    def _grip_targets(self, w: int, stage: int) -> np.ndarray:
        return grip_targets(self.scenes[w], self.model.hands[w], stage)

    def world(self, k: int) -> "WarpSimulation":
        """The protocol view of world ``k`` (created once)."""
        if not 0 <= k < self.n_worlds:
            raise IndexError(f"world {k} outside 0..{self.n_worlds - 1}")
        if k not in self._views:
            view = WarpSpoonSimulation if self.scenes[k].hand.model == "spoon" else WarpSimulation
            self._views[k] = view(self.scenes[k], self.settings, batch=self, world=k)
        return self._views[k]

    def _view_of(self, w: int) -> tuple:
        """(hand, deviations) of world w's view: what ``Simulation`` and ``_deviations`` make of its
        scene, made once for the worlds of one hand and one kind of scene."""
        sc = self.scenes[w]
        key = (sc.hand.model_dump_json(), sc.effects.model_dump_json(), sc.container,
               (sc.settings or {}).get("warp", {}).get("container_query", "section"))
        if key not in self._view_parts:
            hand = self.model.hands[w]
            self._view_parts[key] = [sc.hand_model() if isinstance(hand, RigidHand) else hand, _deviations(sc)]
        hand, deviations = self._view_parts[key]
        return hand, list(deviations)

    # ---- stepping and control --------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        self._advance(int(n))
        self.steps_taken += int(n)
        for view in self._views.values():
            view.steps_taken += int(n)

    def _advance(self, n: int) -> None:
        if not self._ramps:
            self.engine.step(n)
            return
        for _ in range(n):
            keep, index, places = [], [], []
            for rows, start, goal, total, done in self._ramps:  # no two ramps share a particle
                done += 1
                s = min(done / total, 1.0)
                index.append(rows)
                places.append((1 - s) * start + s * goal)
                if done < total:
                    keep.append((rows, start, goal, total, done))
            self._ramps = keep
            if index:  # every world's ramp in one transfer
                self.engine.set_targets(np.concatenate(index), np.concatenate(places))
            self.engine.step(1)

    def set_roll_stage(self, stages: int | Sequence[int]) -> None:
        """Stage per world (an int: the same for all); 0 switches every link off."""
        stages = np.broadcast_to(np.asarray(stages, int), (self.n_worlds,)).copy()
        for w, s in enumerate(stages):
            top = self.model.hands[w].schedule.steps
            if not 0 <= s <= top:
                raise ValueError(f"world {w}: stage {s} outside 0..{top}")
            if s and not self.scenes[w].effects.roll_links:
                raise SceneError(f"world {w}: roll links are off in this scene (effects.roll_links = false)")
        self.engine.set_stages(stages)
        for w, view in self._views.items():
            view.stage = int(stages[w])
        self._set_grips([(w, self._grip_targets(w, int(stages[w]))) for w in range(self.n_worlds)
                         if self.scenes[w].hand.grip])

    def set_hand_pose(self, R: np.ndarray, p: np.ndarray, worlds=None) -> None:
        """Move hand frames: R (3, 3) or (W', 3, 3) hand -> world, p (3,) or (W', 3) apex."""
        ws = self._worlds(worlds)
        self._hand_R[ws] = np.broadcast_to(np.asarray(R, float), (len(ws), 3, 3))
        self._hand_p[ws] = np.broadcast_to(np.asarray(p, float), (len(ws), 3))
        self._retarget(ws)

    def _retarget(self, ws: np.ndarray) -> None:
        index, goal = self._held(ws)
        index = np.concatenate([self._apex[ws], index])
        self._drop_ramps(index)
        self.engine.set_targets(index, np.concatenate([self._hand_p[ws], goal]))

    def _drop_ramps(self, index: np.ndarray) -> None:
        """Forget the ramps of any of the particles ``index`` (their targets are set anew)."""
        if self._ramps:
            taken = np.zeros(len(self.model.x0), bool)
            taken[index] = True
            self._ramps = [r for r in self._ramps if not taken[r[0]].any()]

    def set_grip_targets(self, w: int, targets: np.ndarray) -> None:
        """Hold world ``w``'s grip vertices at ``targets`` (G, 3, hand frame), moved there over
        ``grip_ramp_s`` from where they are (a stage's new places are a fraction of a mm away)."""
        self._set_grips([(w, targets)])

    def _set_grips(self, grips: list) -> None:
        """``set_grip_targets`` for several (world, targets) at once: one transfer for them all."""
        if not grips:
            return
        total = max(1, int(round(float(self.settings["grip_ramp_s"]) / self.dt)))
        index = {w: self._grip_index(w) for w, _ in grips}
        new = [w for w, _ in grips if w not in self._grip_local]
        if new:  # first hold: the vertices stay where they are and become kinematic
            rows = np.concatenate([index[w] for w in new])
            self.engine.set_targets(rows, self.engine.positions(rows), jump=True)
            self.engine.set_inverse_mass(rows, 0.0)
        self._drop_ramps(np.concatenate(list(index.values())))
        for w, targets in grips:
            start = self.engine.target_host[index[w]].astype(float)
            self._grip_local[w] = np.asarray(targets, float)
            self._holding = None
            goal = self._grip_local[w] @ self._hand_R[w].T + self._hand_p[w]
            self._ramps.append((index[w], start, goal, total, 0))

    def engage_grip(self, worlds=None) -> None:
        """Hold the grip at its places for each world's current stage (scenes with hand.grip)."""
        ws = [int(w) for w in self._worlds(worlds)]
        for w in ws:
            if not self.scenes[w].hand.grip:
                raise SceneError(f"world {w}: this scene has no grip (hand.grip = false)")
        self._set_grips([(w, self._grip_targets(w, int(self.engine.stage[w]))) for w in ws])

    def release_particles(self, worlds=None) -> None:
        ws = self._worlds(worlds)
        for w in ws:
            if not self.scenes[w].effects.particles:
                raise NotImplementedError(f"world {w} has no particles")
        m = self.model
        index = ranges(m.particle_start[ws] + m.n_sheet[ws], m.n_balls[ws])
        self.engine.set_inverse_mass(index, m.free_inv_mass[index])

    # ---- state -----------------------------------------------------------------------------
    def _per_world(self, x: np.ndarray, slicer) -> np.ndarray | list[np.ndarray]:
        parts = [x[slicer(w)] for w in range(self.n_worlds)]
        if len({p.shape for p in parts}) == 1:
            return np.stack(parts)
        return parts

    def sheet_vertices(self) -> np.ndarray:
        """(W, N, 3) world-frame sheet vertices in mesh order (a list if meshes differ)."""
        return self._per_world(self.engine.positions(), self.model.sheet_slice)

    def particles(self) -> np.ndarray:
        """(W, P, 3) ball centres (a list if counts differ)."""
        return self._per_world(self.engine.positions(), self.model.ball_slice)

    def device_observation(self, config, **limits):
        """The scoop's per-step observation of every world on the device
        (``xsim.backends.warp.observe.DeviceObservation``; ``run_scoop_batch(observe="device")``);
        ``limits``: ``xsim.scoop.rollout.observation_limits()``."""
        from .observe import DeviceObservation

        return DeviceObservation(self, config, **limits)

    def host_positions(self) -> np.ndarray:
        """Every world's positions on the host (float64, one device read per step)."""
        return self.engine.positions()

    def use_host_positions(self, x: np.ndarray) -> None:
        """Make this batch's views read positions from ``x`` (a forked observer's copy, which
        the parent fills; ``xsim.scoop.observers``) instead of the engine."""
        self.engine._x_host = x

    def get_state(self) -> dict:
        """A snapshot of every world (plain NumPy arrays) from which ``set_state`` resumes exactly."""
        return {
            "backend": "warp",
            "engine": self.engine.get_state(),
            "steps_taken": self.steps_taken,
            "hand_R": self._hand_R.copy(),
            "hand_p": self._hand_p.copy(),
            "grip_local": {int(w): t.copy() for w, t in self._grip_local.items()},
            "ramps": [{"index": i.copy(), "start": a.copy(), "goal": g.copy(), "total": t, "done": d}
                      for i, a, g, t, d in self._ramps],
        }

    def set_state(self, state: dict) -> None:
        if state.get("backend") != "warp" or "engine" not in state:
            raise ValueError("not a warp state: pass what get_state() of a warp simulation returned")
        self.engine.set_state(state["engine"])
        self.steps_taken = int(state["steps_taken"])
        self._hand_R = np.asarray(state["hand_R"], float).copy()
        self._hand_p = np.asarray(state["hand_p"], float).copy()
        self._grip_local = {int(w): np.asarray(t, float).copy() for w, t in state["grip_local"].items()}
        self._holding = None
        self._ramps = [(np.asarray(r["index"]).copy(), np.asarray(r["start"], float).copy(),
                        np.asarray(r["goal"], float).copy(), int(r["total"]), int(r["done"]))
                       for r in state["ramps"]]
        for w, view in self._views.items():
            view.stage = int(self.engine.stage[w])
            view.steps_taken = self.steps_taken

    def load_worlds(self, states: dict[int, dict]) -> None:
        """Put ``states[w]`` (what ``get_state()`` of a one-world simulation of a scene like
        ``scenes[w]`` returned, e.g. a cached rolled hand) into world w; other worlds keep theirs.

        The one-world model and world w of this batch are assembled alike (the same mesh, links,
        balls and order), so the snapshot's arrays are world w's slices here; the worlds given
        one snapshot (a roll bucket's) are written together."""
        m = self.model
        link_start = np.concatenate([[0], np.cumsum(np.bincount(m.link_world, minlength=m.n_worlds))])
        worlds = np.array(list(states), np.int64)
        n, n_links = m.n_sheet[worlds] + m.n_balls[worlds], link_start[worlds + 1] - link_start[worlds]
        shared: dict[int, list[int]] = {}  # snapshot -> positions in ``worlds``
        for i, st in enumerate(states.values()):
            shared.setdefault(id(st), []).append(i)
        bad = np.zeros(len(worlds), bool)
        for group in shared.values():
            one = states[int(worlds[group[0]])]["engine"]
            bad[group] = ((np.shape(one["x"])[1:] != (3,)) | (n[group] != np.shape(one["x"])[0])
                          | (n_links[group] != np.shape(one["link_gap"])[0]))
        if bad.any():
            i = int(np.argmax(bad))
            one = states[int(worlds[i])]["engine"]
            raise ValueError(f"world {worlds[i]}: the snapshot has {np.shape(one['x'])[0]} particles and "
                             f"{np.shape(one['link_gap'])[0]} links; this world has {n[i]} and {n_links[i]}")
        groups = []
        for group in shared.values():
            ws = worlds[group]
            st = states[int(ws[0])]
            one = st["engine"]
            groups.append((m.particle_start[ws][:, None] + np.arange(len(one["x"])),
                           link_start[ws][:, None] + np.arange(len(one["link_gap"])), ws, one))
            self._hand_R[ws], self._hand_p[ws] = st["hand_R"][0], st["hand_p"][0]
        self.engine.load_worlds(groups)
        loaded = np.zeros(len(m.x0), bool)
        loaded[ranges(m.particle_start[worlds], n)] = True
        self._ramps = [r for r in self._ramps if not loaded[r[0]].any()]
        for w, st in states.items():
            self._grip_local.pop(w, None)
            if 0 in st["grip_local"]:
                self._grip_local[w] = np.asarray(st["grip_local"][0], float).copy()
            offset = int(m.particle_start[w])
            self._ramps += [(np.asarray(r["index"]) + offset, np.asarray(r["start"], float).copy(),
                             np.asarray(r["goal"], float).copy(), int(r["total"]), int(r["done"])) for r in st["ramps"]]
            if w in self._views:
                self._views[w].stage = int(self.engine.stage[w])
        self._holding = None



class WarpSimulation(Simulation):
    """One world. Built alone it owns a one-world batch; from ``batch.world(k)`` it is a view."""

    backend = "warp"

    def __init__(self, scene: Scene, settings: dict, batch: WarpBatchSimulation | None = None, world: int = 0):
        self._owns_batch = batch is None
        if batch is None:
            batch = WarpBatchSimulation([scene], settings)
            batch._views[0] = self
        self._batch = batch
        self._world = world
        if self._owns_batch:
            super().__init__(scene, settings)
            self.deviations = _deviations(scene)
        else:  # a view: what ``Simulation`` makes of the scene, the batch has made already
            self.scene, self.settings, self.stage, self.steps_taken = scene, settings, 0, 0
            self.hand, self.deviations = batch._view_of(world)
            self._start = batch.model.x0[batch.model.sheet_slice(world)].copy()  # the sheet at the scene's pose

    # the hand pose is the batch's (world ``_world``)
    @property
    def _hand_R(self) -> np.ndarray:
        return self._batch._hand_R[self._world].copy()

    @_hand_R.setter
    def _hand_R(self, R: np.ndarray) -> None:
        self._batch._hand_R[self._world] = R

    @property
    def _hand_p(self) -> np.ndarray:
        return self._batch._hand_p[self._world].copy()

    @_hand_p.setter
    def _hand_p(self, p: np.ndarray) -> None:
        self._batch._hand_p[self._world] = p

    @property
    def engine(self) -> Engine:
        return self._batch.engine

    def _step(self, n: int) -> None:
        if not self._owns_batch:
            raise RuntimeError("this world is part of a batch: step the batch (WarpBatchSimulation.step)")
        self._batch._advance(n)
        self._batch.steps_taken += n

    def sheet_vertices(self) -> np.ndarray:
        return self.engine.positions(self._batch.model.sheet_slice(self._world))

    def particles(self) -> np.ndarray:
        return self.engine.positions(self._batch.model.ball_slice(self._world))

    def _activate_links(self, stage: int) -> None:
        stages = self.engine.stage.copy()
        stages[self._world] = stage
        self.engine.set_stages(stages)

    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None:
        self._batch.set_hand_pose(R, p, worlds=[self._world])

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        self._batch.set_grip_targets(self._world, targets)

    def release_particles(self) -> None:
        if not self.scene.effects.particles:
            raise NotImplementedError("warp: this scene has no particles")
        self._batch.release_particles([self._world])

    def get_state(self) -> dict:
        """A snapshot (plain arrays) from which ``set_state`` resumes exactly, e.g. a rolled hand
        reused by many rollouts. The state of a world inside a batch is the batch's."""
        if not self._owns_batch:
            raise RuntimeError("this world is part of a batch: snapshot the batch (WarpBatchSimulation.get_state)")
        return self._batch.get_state()

    def set_state(self, state: dict) -> None:
        if not self._owns_batch:
            raise RuntimeError("this world is part of a batch: restore the batch (WarpBatchSimulation.set_state)")
        n = len(self._batch.model.x0)
        if np.shape(state.get("engine", {}).get("x", ())) != (n, 3):
            raise ValueError(f"warp state does not fit this simulation ({n} particles): "
                             "snapshots resume only the scene they came from")
        self._batch.set_state(state)

    def _max_penetration(self) -> float:
        m = self._batch.model
        pen = 0.0
        if m.n_balls[self._world]:
            mine = m.ball_world == self._world
            pen = float(self.engine.ball_penetration()[mine].max())
            if self.scene.effects.table:
                z = self.particles()[:, 2] - m.ball_radius[mine]
                pen = max(pen, float((self.settings["table_height"] - z).max()))
        if self.scene.effects.container_contact:
            s = int(m.particle_start[self._world])
            n = int(m.n_sheet[self._world] + m.n_balls[self._world])
            pen = max(pen, float(self.engine.container_penetration()[s:s + n].max()))
        return max(pen, 0.0)

    def contact_objects(self) -> dict[str, int]:
        m, w = self._batch.model, self._world
        return {"balls": int(m.n_balls[w]), "table": int(m.effects[w].table),
                "container": int(m.containers[w] is not None),
                "self_collision": int(m.self_face_count[w] > 0)}

    def _engine_warnings(self) -> list[str]:
        m, w = self._batch.model, self._world
        x = self.engine.positions(slice(m.sheet_slice(w).start, m.ball_slice(w).stop))  # this world's
        if not np.isfinite(x).all():
            return ["instability: non-finite positions in the warp solver"]
        out = []
        rigid = isinstance(self._batch.model.hands[self._world], RigidHand)  # no edges to strain
        strain = 0.0 if rigid else self.max_edge_strain()
        if strain > 0.05:
            out.append(f"stretch: an edge is strained {100 * strain:.1f}% (solver not converged)")
        if self.engine.graph is None and self.settings["graph"] and hasattr(self.engine, "capture_error"):
            out.append(f"graph capture failed, ran uncaptured: {self.engine.capture_error}")
        return out

    def elastic_energy_and_gradient(self, dtype=np.float64) -> tuple[float, np.ndarray]:
        """The solver's own energy and gradient (hand frame) of the current sheet."""
        from .solver import elastic_energy_and_gradient

        return elastic_energy_and_gradient(self.sheet_in_hand_frame(), self.hand.params, dtype)


class WarpSpoonSimulation(RigidSpoonMixin, WarpSimulation):
    """The rigid spoon on Warp (``hand.model = "spoon"``): its mid-surface mesh as particles all
    held by the hand (``RigidHand``), moved with the hand frame at every substep as the sheet's
    apex and grip are; the balls meet its faces through the sheet's particle-face contact, with
    half the spoon's thickness as the faces' radius."""

    def __init__(self, scene: Scene, settings: dict, batch: WarpBatchSimulation | None = None, world: int = 0):
        super().__init__(scene, settings, batch, world)
        self._init_spoon()

    def _spoon_pose(self) -> tuple[np.ndarray, np.ndarray]:
        apex = self.engine.positions(int(self._batch.model.particle_start[self._world]))
        return self._hand_R.copy(), np.asarray(apex, float)

    def contact_objects(self) -> dict[str, int]:
        m, w = self._batch.model, self._world
        return {**super().contact_objects(), "spoon": int(m.face_count[w])}

