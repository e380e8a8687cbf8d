"""MuJoCo Warp (MJWarp): the MuJoCo backend's own model, many worlds stepped at once on a card.

    sim = MujocoWarpBackend.build(roll_scene(60))                     # one world, Warp's CPU device
    batch = MujocoWarpBackend.build([scene_a, scene_b], device="cuda") # W worlds, one graph per step

The model is the one ``xsim.backends.mujoco`` compiles (the same MJCF builder and settings): it
is put on the device with ``mujoco_warp.put_model`` / ``put_data(nworld=...)`` and stepped by
``mujoco_warp.step``; on CUDA one step (the mass damping and ``step``) is a captured graph.

* Worlds whose scenes compile to the same model (they may differ in ball seed, trajectory and
  stage) share one device model; other worlds get their own (one graph each).
* Per world: roll stage (``eq_active``), hand pose (mocap), grip targets (``site_pos``, batched
  per world) and held balls (``body_gravcomp``, batched per world).
* Mass damping -c m v: as on MuJoCo C, through ``qfrc_applied``, here set by a kernel before
  every step inside the graph.
* MJWarp computes in float32 (MuJoCo C in float64): a Deviation, measured by
  ``benchmarks/compare_mjwarp.py`` per roll bucket (``reports/mujoco-warp/``).
* ``njmax`` / ``nconmax`` come from the scene (equality rows plus a contact allowance per
  contact effect), unless the settings name them; a step that needs more stops with an error
  naming the setting.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..scene import Scene, SceneError
from .base import Backend, BackendUnavailable, Batch, Deviation, Simulation, merge_settings

from .native_output import captured

# Warp's banner and per-module load lines stay off the terminal (kept in the result documents,
# as for the warp backend); XSIM_WARP_VERBOSE=1 keeps them.
_VERBOSE = bool(os.environ.get("XSIM_WARP_VERBOSE"))
try:
    with contextlib.nullcontext() if _VERBOSE else captured("mujoco-warp"):
        import mujoco
        import warp as wp

        if not _VERBOSE:
            wp.config.log_level = wp.LOG_WARNING
            wp.config.quiet = True
        wp.init()
        import mujoco_warp as mjw
except ImportError as err:  # the registry turns this into BackendUnavailable
    raise ImportError(f"{err}; install the gpu extra: pip install 'xsim[gpu]'") from None

from .mujoco import MujocoBackend, MujocoSimulation

__all__ = ["MujocoWarpBackend", "MujocoWarpSimulation", "MujocoWarpBatch"]

# Contacts each contact effect may add per world (an allowance, not a measurement of the
# worst case): the sheet's vertices or rim proxies against a plane or container, a ball's
# contacts with the sheet's elements, other balls and static geoms.
_BALL_SHEET_CONTACTS = 24
_BALL_OTHER_CONTACTS = 12
# Sheet self-collision: element against element where the overlap's layers lie on each other.
# Measured on MuJoCo C (the same model): the roll-120 self-collision hard case on the coarse sheet
# peaks at 1248 contacts for 360 elements, 3.5 an element; allowed: 6 an element.
_SELF_CONTACTS_PER_ELEMENT = 6
_ROWS_PER_CONTACT = {1: 1, 3: 4, 4: 6, 6: 10}  # pyramidal cone: 2 (condim - 1) rows, 1 frictionless


@wp.kernel
def _mass_damping(cm: wp.array(dtype=float), qvel: wp.array2d(dtype=float), qfrc: wp.array2d(dtype=float)):
    w, i = wp.tid()
    qfrc[w, i] = -cm[i] * qvel[w, i]


class MujocoWarpBackend(Backend):
    name = "mujoco-warp"
    # MuJoCo C's effects (the same model); no spoon (its hand is built on MuJoCo C), no export
    # (the MJCF is MuJoCo's: export from the mujoco backend).
    CAPABILITIES = (MujocoBackend.CAPABILITIES - {"spoon", "export"}) | {"batch", "snapshot", "cuda"}
    # Warp's CPU device runs MJWarp's kernels serially: 0.06-0.17 s per step of the roll-60 sheet
    # (a roll, 6800 steps, about 7 min of one core), and the first build of a model compiles its
    # kernels (~2.5 min; cached after). Every claim that builds and steps a model is -m slow:
    # 15-90 s a row on two loaded cores, minutes for a hard case, a roll or the cup (each row's
    # time: reports/mujoco-warp/contract.md, benchmarks/contract_rows.py).
    SLOW_CLAIMS = frozenset({"roll_bucket", "settled", "model_gap", "hang", "hard_case", "cup", "built_objects",
                             "balls_wait", "same_seed", "snapshot", "batch", "material_fields"})
    NO_CHEAP_LEVEL = ("no fidelity study has ranked a cheaper level like faithful on mujoco-warp (xsim fidelity "
                      "--backend mujoco-warp); name one with --cheap-level, or use --fidelity faithful")
    @classmethod
    def version(cls) -> str:
        return f"mujoco-warp {getattr(mjw, '__version__', '4.0.0')} (mujoco {mujoco.__version__}, warp {wp.__version__})"

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            **MujocoBackend.default_settings(),
            "device": "cpu",  # "cpu", "cuda" or "cuda:N"
            "graph": True,  # on CUDA, capture one step as a graph and replay it
            "nconmax": 0,  # contacts per world; 0: sized from the scene
            "njmax": 0,  # constraint rows per world; 0: sized from the scene
            "njmax_nnz": 0,  # constraint Jacobian non-zeros per world; 0: sized from the scene
        }

    @classmethod
    def settings_for(cls, scene: Scene, **overrides: Any) -> dict:
        """The MuJoCo model's settings as the scene gives them to ``mujoco`` (the same model, e.g.
        the scoop's dt 1 ms), then the scene's ``mujoco-warp`` settings, then ``overrides``."""
        mujoco_own = scene.settings.get(MujocoBackend.name, {})
        base = scene.with_updates(settings={**scene.settings, cls.name: {
            **mujoco_own, **scene.settings.get(cls.name, {})}}) if mujoco_own else scene
        settings = merge_settings(cls.default_settings(), base, cls.name)
        settings.update(overrides)
        return settings

    @staticmethod
    def _own_dt(scene: Scene) -> bool:
        return any("dt" in scene.settings.get(n, {}) for n in (MujocoBackend.name, MujocoWarpBackend.name))

    @classmethod
    def check_settings(cls, **settings) -> None:
        cls._validated({**cls.default_settings(), **settings})

    @classmethod
    def _validated(cls, settings: dict) -> dict:
        device = str(settings["device"])
        if device != "cpu" and not device.startswith("cuda"):
            raise SceneError(f"mujoco-warp setting 'device'={device!r}: use 'cpu', 'cuda' or 'cuda:N'")
        if device.startswith("cuda") and wp.get_cuda_device_count() == 0:
            raise BackendUnavailable(f"mujoco-warp device '{device}' asked for, but this machine has no CUDA device")
        for key in ("nconmax", "njmax", "njmax_nnz"):
            if int(settings[key]) < 0:
                raise SceneError(f"mujoco-warp setting '{key}'={settings[key]!r}: must be >= 0 (0: from the scene)")
        return settings

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> "MujocoWarpSimulation":
        settings = cls._validated(settings)
        if scene.effects.particle_sheet_contact and not cls._own_dt(scene):
            settings = {**settings, "dt": settings["dt_particle_sheet"]}
        return MujocoWarpSimulation(scene, settings)

    @classmethod
    def build_batch(cls, scenes: Sequence[Scene], **overrides: Any) -> "MujocoWarpBatch":
        """W worlds; every scene must ask for the same numerical settings."""
        scenes = list(scenes)
        if not scenes:
            raise SceneError("a batch needs at least one scene")
        merged = None
        for k, scene in enumerate(scenes):
            cls.check_effects(scene)
            if scene.hand.model != "sheet":
                raise SceneError(f"backend '{cls.name}' cannot build hand.model = {scene.hand.model!r}")
            s = cls.settings_for(scene, **overrides)
            if scene.effects.particle_sheet_contact and not cls._own_dt(scene):
                s = {**s, "dt": s["dt_particle_sheet"]}
            if merged is None:
                merged = s
            elif s != merged:
                diff = sorted(key for key in s if s[key] != merged.get(key))
                raise SceneError(f"batched worlds must share settings; scene {k} differs in '{diff[0]}'")
        return MujocoWarpBatch(scenes, cls._validated(merged))


def _model_key(scene: Scene) -> str:
    """Scenes with equal keys compile to the same MuJoCo model up to state (balls' start)."""
    d = scene.model_dump(exclude={"name", "trajectory", "stage_s", "settle_s", "hold_s"})
    if d.get("balls"):
        d["balls"].pop("seed", None)
    return json.dumps(d, sort_keys=True, default=str)


def _capacity(sim: MujocoSimulation, settings: dict) -> tuple[int, int, int]:
    """(nconmax, njmax, njmax_nnz) per world for ``sim``'s model: the settings', or sized from
    the scene: the equality rows of the largest roll stage with those always on, plus
    ``_ROWS_PER_CONTACT`` rows for each contact allowed; Jacobian non-zeros per row: a connect
    between two vertex bodies has 6 (3 sliders each), a contact between a ball (6 dofs) and a
    sheet element (3 vertices, 9 dofs) 15: 24 allowed."""
    m, e = sim.model, sim.scene.effects
    n_balls = len(sim.ball_bodies)
    contacts = 0
    points = m.nflexvert + (sim.hand.mesh.rim_steps if (e.table or e.container_contact) else 0)  # + rim proxies
    if e.table:  # a vertex or proxy sphere meets a plane at one point
        contacts += points
    if e.container_contact:  # ... and up to three convex pieces of the container at once (a corner)
        pieces = int(sum(n.startswith("container") for n in
                         (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom))))
        contacts += points * min(pieces, 3)
    if e.sheet_self_collision:
        contacts += _SELF_CONTACTS_PER_ELEMENT * m.nflexelem
    if e.particles:
        contacts += n_balls * ((_BALL_SHEET_CONTACTS if e.particle_sheet_contact else 0) + _BALL_OTHER_CONTACTS)
    condim = int(max(m.geom_condim.max(initial=1), m.flex_condim.max(initial=1)))
    d = sim.data  # the start, after mj_forward: what the first step needs at least
    nconmax = int(settings["nconmax"]) or max(8, contacts, 2 * d.ncon)
    staged = [len(ids) for ids in sim.stage_equalities]
    eq_rows = 3 * (m.neq - sum(staged) + max(staged, default=0))
    contact_rows = _ROWS_PER_CONTACT.get(condim, 10) * nconmax
    njmax = int(settings["njmax"]) or max(16, eq_rows + contact_rows, 2 * d.nefc)
    nnz = int(settings["njmax_nnz"]) or max(64, 6 * eq_rows + 24 * contact_rows)
    return nconmax, njmax, nnz


def _floor_friction(mjm) -> int:
    """Raise the friction coefficients a geom's condim uses (sliding at 3, torsional at 4,
    rolling at 6) to MuJoCo's floor ``mjMINMU`` in place; the number raised. MJWarp warns that a
    coefficient below it may give NaN; MuJoCo C floors them at ``mjMINMU`` when it builds a
    contact's constraint, so the contact is the same."""
    raised = 0
    for index, condim in ((0, 3), (1, 4), (2, 6)):
        use = mjm.geom_condim >= condim
        low = use & (mjm.geom_friction[:, index] < mujoco.mjMINMU)
        mjm.geom_friction[low, index] = mujoco.mjMINMU
        raised += int(low.sum())
    return raised


class _Group:
    """Worlds sharing one device model: their global indices and the device model and data."""

    def __init__(self, host: "MujocoWarpSimulation", worlds: list[int], scenes: list[Scene], settings: dict,
                 device):
        self.host, self.worlds = host, np.asarray(worlds, int)
        self.local = {int(w): k for k, w in enumerate(worlds)}
        mjm, mjd = host.model, host.data
        nw = len(worlds)
        self.nconmax, self.njmax, self.njmax_nnz = _capacity(host, settings)
        batched = {}
        if host.scene.hand.grip:
            batched["site_pos"] = nw
        if len(host.ball_bodies):
            batched["body_gravcomp"] = nw
        self.friction_floored = _floor_friction(mjm)
        with wp.ScopedDevice(device), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                self.m = mjw.put_model(mjm, batch_sizes=batched or None)
            except NotImplementedError as err:
                raise SceneError(f"mujoco-warp cannot build this scene: {err}") from None
            if mjd.ncon > self.nconmax or mjd.nefc > self.njmax:
                key, need, have = ("nconmax", mjd.ncon, self.nconmax) if mjd.ncon > self.nconmax else \
                    ("njmax", mjd.nefc, self.njmax)
                raise SceneError(f"mujoco-warp: the scene starts with {need} {'contacts' if key == 'nconmax' else 'constraint rows'} "
                                 f"per world, more than {key}={have}; set settings.mujoco-warp.{key} higher "
                                 "(0: sized from the scene)")
            self.d = mjw.put_data(mjm, mjd, nworld=nw, nconmax=self.nconmax, njmax=self.njmax,
                                 njmax_nnz=self.njmax_nnz)
        # MJWarp prints a line per world and step on an overflow; xsim reads the bits instead
        # (check_capacity: an error naming the setting; the solver's iteration cap: a warning)
        self.m.opt.warn_overflow = 0
        self.iteration_capped = np.zeros(nw, bool)  # per world, in the last step call
        self.warnings = sorted({str(w.message).splitlines()[0] for w in caught})
        self.device = device
        cm = host.mass_damping()
        self.damping = wp.array(cm, dtype=float, device=device) if cm.any() else None
        self.ball_qpos = np.array([mjm.jnt_qposadr[mjm.body_jntadr[b]] for b in host.ball_bodies], int)
        if len(self.ball_qpos) and nw > 1:  # each world's own ball starts (its seed)
            qpos = self.d.qpos.numpy()
            for k, scene in enumerate(scenes):
                starts = host._ball_starts(scene)
                for i, adr in enumerate(self.ball_qpos):
                    qpos[k, adr:adr + 3] = starts[i]
            self.d.qpos.assign(qpos)
        self.graph = None
        self.capture_error = ""
        self._cache: dict[str, np.ndarray] = {}
        self._dirty: set[str] = set()
        with wp.ScopedDevice(device):
            mjw.forward(self.m, self.d)
        if wp.get_device(device).is_cuda and settings["graph"]:
            put = self.state_arrays()
            with wp.ScopedDevice(device):
                self._step_once()  # compile outside the capture
                try:
                    with wp.ScopedCapture() as cap:
                        self._step_once()
                    self.graph = cap.graph
                except Exception as err:  # noqa: BLE001 - ran uncaptured, said in the warnings
                    self.capture_error = f"{type(err).__name__}: {err}"[:200]
            self.set_arrays(put)  # undo the compile and capture steps
            self.refresh()

    def _step_once(self) -> None:
        if self.damping is not None:
            wp.launch(_mass_damping, dim=(len(self.worlds), self.m.nv), inputs=[self.damping, self.d.qvel],
                      outputs=[self.d.qfrc_applied])
        mjw.step(self.m, self.d)

    def step(self, n: int) -> None:
        self.flush()
        self._cache.clear()
        with wp.ScopedDevice(self.device):
            for _ in range(n):
                if self.graph is not None:
                    wp.capture_launch(self.graph)
                else:
                    self._step_once()
        self.check_capacity()

    def check_capacity(self) -> None:
        """Raise where a world needed more rows or contacts than allocated; note (and clear) the
        worlds whose solver stopped at its iteration cap in this step call."""
        over = self.read("overflow")
        capped = int(mjw.OverflowType.ITERATIONS) | int(mjw.OverflowType.LS_ITERATIONS)
        self.iteration_capped = (over & capped) != 0
        if self.iteration_capped.any():
            self.write("overflow", over & ~capped)
        nefc = self.read("nefc")
        if (over & int(mjw.OverflowType.NEFC)).any() or (nefc > self.njmax).any():
            w = int(self.worlds[np.flatnonzero((over & int(mjw.OverflowType.NEFC)) | (nefc > self.njmax))[0]])
            raise SceneError(f"mujoco-warp world {w}: more constraint rows than njmax={self.njmax}; set "
                               f"settings.mujoco-warp.njmax higher (it is sized from the scene when 0)")
        if (over & int(mjw.OverflowType.NJMAX_NNZ)).any():
            w = int(self.worlds[np.flatnonzero(over & int(mjw.OverflowType.NJMAX_NNZ))[0]])
            raise SceneError(f"mujoco-warp world {w}: more constraint Jacobian non-zeros than njmax_nnz="
                               f"{self.njmax_nnz}; set settings.mujoco-warp.njmax_nnz higher (sized from the scene when 0)")
        bits = int(mjw.OverflowType.NARROWPHASE) | int(mjw.OverflowType.BROADPHASE)
        if (over & bits).any() or int(self.read("nacon")[0]) > self.d.naconmax:
            w = int(self.worlds[np.flatnonzero(over & bits)[0]]) if (over & bits).any() else int(self.worlds[0])
            raise SceneError(f"mujoco-warp world {w}: more contacts than nconmax={self.nconmax} per world; set "
                               f"settings.mujoco-warp.nconmax higher (it is sized from the scene when 0)")

    # ---- host copies: one read per field per step; edits go to the device before the next step
    def read(self, field: str) -> np.ndarray:
        """The host copy of ``field`` (all worlds of the group), with any edits not yet flushed."""
        if field not in self._cache:
            src = self.m if field in ("site_pos", "body_gravcomp") else self.d
            self._cache[field] = getattr(src, field).numpy()
        return self._cache[field]

    def contact(self, field: str) -> np.ndarray:
        """The host copy of ``d.contact.<field>`` (every world's contacts, first ``nacon`` valid)."""
        key = f"contact.{field}"
        if key not in self._cache:
            self._cache[key] = getattr(self.d.contact, field).numpy()
        return self._cache[key]

    def write(self, field: str, value: np.ndarray) -> None:
        """Set the host copy of ``field``; it reaches the device at the next ``flush``."""
        self._cache[field] = np.ascontiguousarray(value)
        self._dirty.add(field)

    def edit(self, field: str) -> np.ndarray:
        """The host copy of ``field`` to change in place (one device write per field per step)."""
        self._dirty.add(field)
        return self.read(field)

    def flush(self) -> None:
        for field in sorted(self._dirty):
            dst = self.m if field in ("site_pos", "body_gravcomp") else self.d
            getattr(dst, field).assign(self._cache[field])
        self._dirty.clear()

    _STATE = ("qpos", "qvel", "act", "qacc_warmstart", "eq_active", "mocap_pos", "mocap_quat", "time")

    def state_arrays(self) -> dict[str, np.ndarray]:
        out = {f: self.read(f).copy() for f in self._STATE}
        if "site_pos" in self._batched_fields():
            out["site_pos"] = self.read("site_pos").copy()
        if "body_gravcomp" in self._batched_fields():
            out["body_gravcomp"] = self.read("body_gravcomp").copy()
        return out

    def _batched_fields(self) -> set[str]:
        out = set()
        if self.host.scene.hand.grip:
            out.add("site_pos")
        if len(self.host.ball_bodies):
            out.add("body_gravcomp")
        return out

    def set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        for f, v in arrays.items():
            self.write(f, v)

    def refresh(self) -> None:
        """Derived quantities (positions of bodies and flex vertices) of the state as edited;
        the solver's warm start as it was (``forward`` leaves it for the next step)."""
        warm = self.read("qacc_warmstart").copy()
        self.flush()
        with wp.ScopedDevice(self.device):
            mjw.forward(self.m, self.d)
        self._cache.clear()
        self.write("qacc_warmstart", warm)
        self.flush()


class MujocoWarpBatch(Batch):
    """W worlds on MJWarp. ``world(k)`` is a protocol ``Simulation`` view of world k (its host
    model compiled once, on first use); step the batch, not the views."""

    backend = "mujoco-warp"

    def __init__(self, scenes: list[Scene], settings: dict, first: "MujocoWarpSimulation | None" = None):
        self.scenes = list(scenes)
        self.settings = settings
        self.steps_taken = 0
        self.device = str(settings["device"])
        self._stage = {w: 0 for w in range(self.n_worlds)}
        self._views: dict[int, MujocoWarpSimulation] = {}
        self._group_of: dict[int, _Group] = {}
        by_key: dict[str, list[int]] = {}
        for w, scene in enumerate(self.scenes):
            by_key.setdefault(_model_key(scene), []).append(w)
        self.groups = []
        for worlds in by_key.values():
            w0 = worlds[0]
            host = first if (first is not None and w0 == 0) else \
                MujocoWarpSimulation(self.scenes[w0], settings, batch=self, world=w0)
            self._views[w0] = host
            group = _Group(host, worlds, [self.scenes[w] for w in worlds], settings, self.device)
            self.groups.append(group)
            for w in worlds:
                self._group_of[w] = group
            host.add_engine_deviations(group)
        self._hand_R = np.stack([s.hand_rotation() for s in self.scenes])
        self._hand_p = np.array([s.hand.position for s in self.scenes], float)
        self._live = True

    @property
    def dt(self) -> float:
        return float(self.settings["dt"])

    def where(self, w: int) -> tuple[_Group, int]:
        g = self._group_of[int(w)]
        return g, g.local[int(w)]

    def world(self, k: int) -> "MujocoWarpSimulation":
        if not 0 <= k < self.n_worlds:
            raise IndexError(f"world {k} outside 0..{self.n_worlds - 1}")
        if k not in self._views:
            self._views[k] = MujocoWarpSimulation(self.scenes[k], self.settings, batch=self, world=k)
        return self._views[k]

    # ---- stepping and control ------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for g in self.groups:
            g.step(int(n))
        self.steps_taken += int(n)
        for view in self._views.values():
            view.steps_taken = self.steps_taken

    def set_roll_stage(self, stages: int | Sequence[int]) -> None:
        stages = np.broadcast_to(np.asarray(stages, int), (self.n_worlds,)).copy()
        for w, s in enumerate(stages):
            top = self._group_of[w].host.hand.schedule.steps
            if not 0 <= s <= top:
                raise ValueError(f"world {w}: stage {s} outside 0..{top}")
            if s and not self.scenes[w].effects.roll_links:
                raise SceneError(f"world {w}: roll links are off in this scene (effects.roll_links = false)")
        for w, s in enumerate(stages):
            self.world_stage(w, int(s))

    def world_stage(self, w: int, stage: int) -> None:
        """World ``w``'s roll links to ``stage`` (and its grip, if any, to that stage's places)."""
        g, k = self.where(w)
        active = g.edit("eq_active")
        for ids in g.host.stage_equalities:
            active[k, ids] = False
        if stage:
            active[k, g.host.stage_equalities[stage - 1]] = True
        self._stage[w] = stage
        if w in self._views:
            self._views[w].stage = stage
        if self.scenes[w].hand.grip:
            self.set_sites(w, self._views_or_host(w).grip_targets(stage))

    def _views_or_host(self, w: int) -> "MujocoWarpSimulation":
        return self._views.get(w) or self._group_of[w].host

    def set_hand_pose(self, R: np.ndarray, p: np.ndarray, worlds=None) -> None:
        ws = self._worlds(worlds)
        R = np.broadcast_to(np.asarray(R, float), (len(ws), 3, 3))
        p = np.broadcast_to(np.asarray(p, float), (len(ws), 3))
        for k, w in enumerate(ws):
            self._hand_R[w], self._hand_p[w] = R[k], p[k]
            if w in self._views:
                self._views[w]._hand_R, self._views[w]._hand_p = R[k].copy(), p[k].copy()
            self.set_mocap(int(w), R[k], p[k])

    def set_mocap(self, w: int, R: np.ndarray, p: np.ndarray) -> None:
        g, k = self.where(w)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, float).ravel())
        g.edit("mocap_pos")[k, 0] = p
        g.edit("mocap_quat")[k, 0] = quat

    def set_sites(self, w: int, targets: np.ndarray) -> None:
        """World ``w``'s grip sites (on the mocap hand body) at ``targets`` (G, 3), hand frame."""
        g, k = self.where(w)
        g.edit("site_pos")[k, g.host.grip_sites] = targets

    def engage_grip(self, worlds=None) -> None:
        for w in self._worlds(worlds):
            if not self.scenes[w].hand.grip:
                raise SceneError(f"world {w}: this scene has no grip (hand.grip = false)")
            self.set_sites(int(w), self._views_or_host(int(w)).grip_targets(self._stage[int(w)]))

    def release_particles(self, worlds=None) -> None:
        for w in self._worlds(worlds):
            if not self.scenes[w].effects.particles:
                raise NotImplementedError(f"world {w} has no particles")
            g, k = self.where(w)
            g.edit("body_gravcomp")[k, g.host.ball_bodies] = 0.0

    # ---- state ---------------------------------------------------------------------------------
    def get_world_state(self, w: int) -> dict:
        g, k = self.where(w)
        arrays = {f: np.array(v[k]) for f, v in g.state_arrays().items()}
        return {"backend": "mujoco-warp", "arrays": arrays, "stage": self._stage[w], "steps_taken": self.steps_taken,
                "hand_R": self._hand_R[w].copy(), "hand_p": self._hand_p[w].copy()}

    def set_world_states(self, states: dict[int, dict], steps_taken: int | None = None) -> None:
        touched = {}
        for w, st in states.items():
            if st.get("backend") != "mujoco-warp" or "arrays" not in st:
                raise ValueError("not a mujoco-warp state: pass what get_state() of a mujoco-warp simulation returned")
            g, k = self.where(w)
            full = touched.setdefault(id(g), (g, g.state_arrays()))[1]
            for f, v in st["arrays"].items():
                if f not in full or np.shape(full[f][k]) != np.shape(v):
                    raise ValueError(f"world {w}: the snapshot's {f} has shape {np.shape(v)}; this world's is "
                                     f"{np.shape(full[f][k]) if f in full else 'absent'}: snapshots resume only "
                                     "a scene like the one they came from")
                full[f][k] = v
            self._stage[w] = int(st["stage"])
            self._hand_R[w], self._hand_p[w] = np.asarray(st["hand_R"], float), np.asarray(st["hand_p"], float)
            if w in self._views:
                v = self._views[w]
                v.stage, v._hand_R, v._hand_p = self._stage[w], self._hand_R[w].copy(), self._hand_p[w].copy()
        for g, full in touched.values():
            g.set_arrays(full)
            g.refresh()
        if steps_taken is not None:
            self.steps_taken = int(steps_taken)
            for view in self._views.values():
                view.steps_taken = self.steps_taken

    def get_state(self) -> dict:
        """A snapshot of every world from which ``set_state`` resumes this batch exactly."""
        return {"backend": "mujoco-warp", "worlds": {w: self.get_world_state(w) for w in range(self.n_worlds)},
                "steps_taken": self.steps_taken}

    def set_state(self, state: dict) -> None:
        if state.get("backend") != "mujoco-warp" or "worlds" not in state:
            raise ValueError("not a mujoco-warp batch state: pass what get_state() of a mujoco-warp batch returned")
        self.set_world_states({int(w): st for w, st in state["worlds"].items()}, steps_taken=state["steps_taken"])

    def load_worlds(self, states: dict[int, dict]) -> None:
        """Put ``states[w]`` (what ``get_state()`` of a one-world simulation of a scene like
        ``scenes[w]`` returned, e.g. a cached rolled hand) into world w; other worlds keep theirs."""
        self.set_world_states(states)


class MujocoWarpSimulation(MujocoSimulation):
    """One world: built alone it owns a one-world batch; from ``batch.world(k)`` it is a view.

    The host MuJoCo model and data (``model``, ``data``) are MuJoCo C's compile of the scene; the
    state lives on the device and is read from there."""

    backend = "mujoco-warp"

    def __init__(self, scene: Scene, settings: dict, batch: MujocoWarpBatch | None = None, world: int = 0):
        self._batch = None
        super().__init__(scene, settings)  # the MuJoCo backend's model, compiled on the host
        self.deviations.append(Deviation(
            what="arithmetic precision", asked="MuJoCo C's float64", used="float32 (MJWarp's only precision)",
            why="MJWarp computes in float32; measured on Warp's CPU device at rolls 20-120 (the roll scene, "
                "benchmarks/compare_mjwarp.py, reports/mujoco-warp/), its rolled cone is MuJoCo C's to 1e-4 deg of "
                "half-angle, 3e-5 mm of rim, 8e-4 mm out of round and 7e-4 deg of tilt"))
        self._world = world
        self._owns_batch = batch is None
        if batch is None:
            batch = MujocoWarpBatch([scene], settings, first=self)
        self._batch = batch
        if not self._owns_batch and getattr(batch, "_live", False):  # a view made after the batch: its world as it is now
            self.stage = batch._stage[world]
            self.steps_taken = batch.steps_taken
            self._hand_R, self._hand_p = batch._hand_R[world].copy(), batch._hand_p[world].copy()
            self.add_engine_deviations(batch._group_of[world])

    def add_engine_deviations(self, group: _Group) -> None:
        """What ``mujoco_warp.put_model`` warned about for this world's model, as deviations."""
        if group.friction_floored:
            self.deviations.append(Deviation(
                what="friction coefficients below mjMINMU", asked="below mjMINMU (torsional: 0, off)",
                used=float(mujoco.mjMINMU),
                why=f"{group.friction_floored} coefficients a geom's condim uses (torsional, with the balls' "
                    "rolling friction at condim 6) raised to mjMINMU on the device: MJWarp warns that lower ones "
                    "may give NaN; MuJoCo C uses mjMINMU for them in its contact constraints too"))
        for w in group.warnings:
            self.deviations.append(Deviation(what="MJWarp warning", asked="the MuJoCo model", used=w,
                                             why="mujoco_warp.put_model warned about this model"))

    def _ball_starts(self, scene: Scene) -> np.ndarray:
        from ..placement import ball_starts

        return ball_starts(scene, self.hand, self._hand_R, self._hand_p)

    def _live(self) -> bool:
        return self._batch is not None and self._world in self._batch._group_of

    # ---- protocol ------------------------------------------------------------------------------
    def _step(self, n: int) -> None:
        if not self._owns_batch:
            raise RuntimeError("this world is part of a batch: step the batch (MujocoWarpBatch.step)")
        for g in self._batch.groups:
            g.step(n)
        self._batch.steps_taken += n

    def _read(self, field: str) -> np.ndarray:
        g, k = self._batch.where(self._world)
        return g.read(field)[k]

    def sheet_vertices(self) -> np.ndarray:
        if not self._live():
            return super().sheet_vertices()
        return np.asarray(self._read("flexvert_xpos")[: self.hand.mesh.n_vertices], float)

    def particles(self) -> np.ndarray:
        if not len(self.ball_bodies):
            return np.zeros((0, 3))
        if not self._live():
            return super().particles()
        return np.asarray(self._read("xpos")[self.ball_bodies], float)

    def _activate_links(self, stage: int) -> None:
        self._batch.world_stage(self._world, stage)

    def set_roll_stage(self, stage: int) -> None:
        if not 0 <= stage <= self.hand.schedule.steps:
            raise ValueError(f"stage {stage} outside 0..{self.hand.schedule.steps}")
        if stage and not self.scene.effects.roll_links:
            raise SceneError("roll links are off in this scene (effects.roll_links = false)")
        self._batch.world_stage(self._world, stage)  # grip targets included
        self.stage = stage

    def _set_mocap(self, R: np.ndarray, p: np.ndarray) -> None:
        if not self._live():
            super()._set_mocap(R, p)
            return
        self._batch.set_mocap(self._world, R, p)

    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None:
        self._batch.set_hand_pose(R, p, worlds=[self._world])

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        self._batch.set_sites(self._world, targets)

    def release_particles(self) -> None:
        self._batch.release_particles([self._world])

    def get_state(self) -> dict:
        return self._batch.get_world_state(self._world)

    def set_state(self, state: dict) -> None:
        self._batch.set_world_states({self._world: state}, steps_taken=state.get("steps_taken"))
        self.stage = int(state["stage"])

    def export_model(self) -> tuple[str, str]:
        return Simulation.export_model(self)

    def _max_penetration(self) -> float:
        """Deepest ball penetration (m) into the sheet, container or table (as on MuJoCo C)."""
        if not len(self.ball_geoms):
            return 0.0
        g, k = self._batch.where(self._world)
        n = min(int(g.read("nacon")[0]), g.d.naconmax)
        if n == 0:
            return 0.0
        # contacts of the constraint solver (ContactType.CONSTRAINT, bit 0, not exported by mujoco_warp),
        # not the sensor's or the effective metric's passive ones
        constraint = (g.contact("type")[:n] & 1) != 0
        mine = (g.contact("worldid")[:n] == k) & constraint
        geom = g.contact("geom")[:n][mine]
        dist = g.contact("dist")[:n][mine]
        # the flex side of a contact is geom -1 (MJWarp leaves ``flex`` at 0, not -1, on geom-geom
        # contacts: it cannot tell a ball on the bowl from a ball on the sheet)
        on_sheet = (geom < 0).any(axis=1)
        return self._ball_penetration(geom[:, 0], geom[:, 1], dist, on_sheet)

    def _engine_warnings(self) -> list[str]:
        out = []
        x = self.sheet_vertices()
        if not np.isfinite(x).all():
            out.append("instability: non-finite positions in MJWarp")
        g, k = self._batch.where(self._world)
        if g.iteration_capped[k]:
            out.append(f"solver stopped at its iteration cap ({self.settings['iterations']}) in the last "
                       "step call (MJWarp's overflow bit ITERATIONS or LS_ITERATIONS)")
        if g.capture_error:
            out.append(f"graph capture failed, ran uncaptured: {g.capture_error}")
        return out
