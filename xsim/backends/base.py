"""The backend protocol: one small interface every engine implements.

    backend = get_backend("mujoco")          # imported only now
    sim = backend.build(scene)               # one world; refuses effects it cannot do
    sim.set_roll_stage(k); sim.step(n)       # staged roll links, n steps of settings["dt"]
    sim.sheet_vertices(); sim.particles(); sim.set_hand_pose(R, p); sim.diagnostics()
    batch = backend.build([scene_a, ...])    # W worlds behind one interface (``Batch``)
    batch.world(k)                           # world k as a ``Simulation``, for metrics

What a backend can do is data, ``Backend.CAPABILITIES``: the scene effects it can simulate
(``xsim.scene.EFFECTS``) and the features in ``FEATURES``. Callers ask ``backend.can(name)``,
never for a backend's name:

* ``batch``: ``build(scenes)`` steps all worlds in one engine (one set of launches per step);
  without it, ``build(scenes)`` gives a ``SerialBatch`` that steps them one after another.
* ``snapshot``: ``get_state`` / ``set_state`` resume a simulation exactly (the rolled-hand cache).
* ``export``: ``export_model()`` returns the engine's own model file (MuJoCo: MJCF).
* ``cuda``: the ``device`` setting accepts ``cuda`` / ``cuda:N``.
* ``exact``: the backend gives the shared model's own answer (its static equilibrium, no
  dynamics): the yardstick the others are measured against (``error_vs_model`` in validate).
* ``spoon``: it builds the rigid spoon hand model (``hand.model = "spoon"``,
  ``xsim.hand_models.spoon``) through ``Backend._build_spoon``; a backend without it refuses
  such a scene in one line.

A backend translates the scene into its engine and back. Physics decisions shared by all
backends (the stage schedule, the metrics, what "stable" means) live outside the backends
(``xsim.roll``, ``xsim.metrics``). Where a backend must deviate from the abstract sheet (a
stiffness cap, a coarser contact model) it says so in ``Simulation.deviations``.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from .. import placement
from ..hand_models import Hand, reference_energy
from ..scene import EFFECTS, Scene, SceneError

__all__ = [
    "Backend",
    "Batch",
    "SerialBatch",
    "FEATURES",
    "Simulation",
    "Deviation",
    "Diagnostics",
    "BackendUnavailable",
    "REGISTRY",
    "get_backend",
    "registered_backends",
    "installed_backends",
    "backend_versions",
    "merge_settings",
]


FEATURES = ("batch", "snapshot", "export", "cuda", "exact", "spoon")


class BackendUnavailable(RuntimeError):
    """The backend's engine is not installed or cannot run here (one line for the user)."""


@dataclass
class Deviation:
    """Where a backend could not build the abstract sheet as specified."""

    what: str  # e.g. "spring stiffness"
    asked: Any
    used: Any
    why: str


@dataclass
class Diagnostics:
    non_finite: bool
    max_link_gap: float  # m, over active roll links
    max_penetration: float  # m, particles into sheet/container/table (0 without particles)
    max_displacement: float  # m, largest vertex distance from its start
    reference_energy: float  # J, the NumPy eq. (2) energy of the current sheet
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def merge_settings(defaults: dict, scene: Scene, backend: str) -> dict:
    """Defaults overridden by ``scene.settings[backend]``; unknown keys are errors."""
    overrides = scene.settings.get(backend, {})
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise SceneError(
            f"unknown {backend} setting '{unknown[0]}'; allowed: {', '.join(sorted(defaults))}"
        )
    merged = dict(defaults)
    for key, value in overrides.items():
        want = type(defaults[key])
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want):
            raise SceneError(f"{backend} setting '{key}'={value!r}: expected {want.__name__}")
        merged[key] = value
    return merged


class _Clock:
    """Simulated time from the steps taken at ``settings["dt"]``."""

    settings: dict
    steps_taken: int

    @property
    def dt(self) -> float:
        return float(self.settings["dt"])

    @property
    def time(self) -> float:
        return self.steps_taken * self.dt


class Simulation(_Clock, ABC):
    """A built scene in one engine. Positions are world-frame metres."""

    backend: str
    scene: Scene
    hand: Hand
    settings: dict
    deviations: list[Deviation]

    def __init__(self, scene: Scene, settings: dict):
        self.scene = scene
        self.hand = scene.hand_model()
        self.settings = settings
        self.deviations = []
        self.stage = 0
        self.steps_taken = 0
        self._hand_R = scene.hand_rotation()
        self._hand_p = np.asarray(scene.hand.position, float)
        self._start = self.hand_to_world(self.hand.start_positions(scene.hand.precone_slope))

    # ---- engine-specific -------------------------------------------------------------------
    @abstractmethod
    def _step(self, n: int) -> None: ...

    @abstractmethod
    def sheet_vertices(self) -> np.ndarray:
        """(N, 3) sheet vertex positions, in the order of the hand model's mesh."""

    def particles(self) -> np.ndarray:
        """(P, 3) particle centres; empty without particles."""
        return np.zeros((0, 3))

    @abstractmethod
    def _activate_links(self, stage: int) -> None:
        """Switch the links of ``stage`` on and every other stage's off (0: none)."""

    @abstractmethod
    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None: ...

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        """Hold the grip vertices at ``targets`` (G, 3), hand frame (only if ``hand.grip``)."""
        raise NotImplementedError(f"{self.backend} cannot grip")

    def grip_targets(self, stage: int) -> np.ndarray:
        """Hand-frame places of the grip ring at ``stage`` (``xsim.placement.grip_targets``)."""
        return placement.grip_targets(self.scene, self.hand, stage)

    def engage_grip(self) -> None:
        """Hold the grip ring at its place for the current stage (scenes with ``hand.grip``)."""
        if not self.scene.hand.grip:
            raise SceneError("this scene has no grip (hand.grip = false)")
        self._set_grip_targets(self.grip_targets(self.stage))

    def release_particles(self) -> None:
        """Let the particles fall (they are held still at their start until now)."""
        raise NotImplementedError(f"{self.backend} has no particles")

    def get_state(self) -> dict:
        """A snapshot (plain arrays) from which ``set_state`` resumes this simulation exactly,
        e.g. a rolled hand reused by many rollouts."""
        raise NotImplementedError(f"{self.backend} cannot snapshot its state")

    def set_state(self, state: dict) -> None:
        raise NotImplementedError(f"{self.backend} cannot restore a state")

    @abstractmethod
    def contact_objects(self) -> dict[str, int]:
        """What the engine built for contact, counted: ``balls``, ``table`` (0/1), ``container``
        (collision shapes of the container), ``self_collision`` (0/1, sheet against itself); a
        spoon scene also ``spoon`` (collision shapes of the rigid spoon). A scene gets only what its effects name."""

    def export_model(self) -> tuple[str, str]:
        """The engine's own model file as (text, file suffix) (capability ``export``)."""
        raise SceneError(f"backend '{self.backend}' cannot export its model")

    def _max_penetration(self) -> float:
        return 0.0

    # ---- the hand's rigid parts (every hand model) -------------------------------------------
    def mount_points(self) -> np.ndarray:
        """(M, 3) world positions of the hand's rigid parts, measured: the mount's sheet vertices
        (apex and grip, ``hand.mount.vertices``); a rigid hand model's whole surface."""
        return self.sheet_vertices()[self.hand.mount.vertices]

    def apex_position(self) -> np.ndarray:
        """(3,) measured world position of the hand frame's origin on the hand: the apex vertex;
        a rigid hand model's lowest point."""
        return self.sheet_vertices()[self.hand.mount.apex]

    def _engine_warnings(self) -> list[str]:
        return []

    # ---- shared ------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        self._step(int(n))
        self.steps_taken += int(n)

    def set_roll_stage(self, stage: int) -> None:
        if not 0 <= stage <= self.hand.schedule.steps:
            raise ValueError(f"stage {stage} outside 0..{self.hand.schedule.steps}")
        if stage and not self.scene.effects.roll_links:
            raise SceneError("roll links are off in this scene (effects.roll_links = false)")
        self._activate_links(stage)
        self.stage = stage
        if self.scene.hand.grip:
            self._set_grip_targets(self.grip_targets(stage))

    def set_hand_pose(self, R: np.ndarray, p: np.ndarray) -> None:
        """Move the hand frame (rotation R: hand -> world, apex position p)."""
        self._hand_R = np.asarray(R, float)
        self._hand_p = np.asarray(p, float)
        self._move_hand(self._hand_R, self._hand_p)

    def hand_to_world(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) @ self._hand_R.T + self._hand_p

    def world_to_hand(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - self._hand_p) @ self._hand_R

    def sheet_in_hand_frame(self) -> np.ndarray:
        return self.world_to_hand(self.sheet_vertices())

    def ball_start_positions(self) -> np.ndarray:
        """(P, 3) world start centres of the scene's balls (``xsim.placement.ball_starts``)."""
        return placement.ball_starts(self.scene, self.hand, self._hand_R, self._hand_p)

    def link_gaps(self) -> np.ndarray:
        if self.stage == 0:
            return np.zeros(0)
        x = self.sheet_vertices()
        pairs = self.hand.schedule.stages[self.stage - 1]
        return np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)

    def max_edge_strain(self) -> float:
        """Largest |length / rest length - 1| over the sheet's edges."""
        prm = self.hand.params
        x = self.sheet_vertices()
        length = np.linalg.norm(x[prm.edges[:, 1]] - x[prm.edges[:, 0]], axis=1)
        return float(np.abs(length / prm.rest_length - 1).max())

    def diagnostics(self) -> Diagnostics:
        x = self.sheet_vertices()
        finite = bool(np.isfinite(x).all() and np.isfinite(self.particles()).all())
        gaps = self.link_gaps()
        energy = reference_energy(self.world_to_hand(x), self.hand.params) if finite else float("nan")
        return Diagnostics(
            non_finite=not finite,
            max_link_gap=float(gaps.max()) if gaps.size else 0.0,
            max_penetration=float(self._max_penetration()),
            max_displacement=float(np.linalg.norm(x - self._start, axis=1).max()) if finite else float("inf"),
            reference_energy=float(energy),
            warnings=self._engine_warnings(),
        )


class Batch(_Clock, ABC):
    """W worlds of one backend behind one interface; world ``k`` is ``world(k)``, a ``Simulation``.

    Arrays come per world: ``sheet_vertices()`` is (W, N, 3) (a list if meshes differ). Control
    calls take a value for all worlds or one per world, and ``worlds=`` to address a subset."""

    backend: str
    scenes: list[Scene]
    settings: dict
    steps_taken: int

    @property
    def n_worlds(self) -> int:
        return len(self.scenes)

    def _worlds(self, worlds) -> np.ndarray:
        return np.arange(self.n_worlds) if worlds is None else np.atleast_1d(np.asarray(worlds, int))

    @abstractmethod
    def world(self, k: int) -> Simulation: ...

    @abstractmethod
    def step(self, n: int = 1) -> None: ...

    @abstractmethod
    def set_roll_stage(self, stages: int | Sequence[int]) -> None: ...

    @abstractmethod
    def set_hand_pose(self, R: np.ndarray, p: np.ndarray, worlds=None) -> None: ...

    @abstractmethod
    def release_particles(self, worlds=None) -> None: ...

    @abstractmethod
    def engage_grip(self, worlds=None) -> None: ...

    @abstractmethod
    def load_worlds(self, states: dict[int, dict]) -> None:
        """Put ``states[w]`` (a one-world snapshot of a scene like ``scenes[w]``) into world w."""

    def sheet_vertices(self):
        return _stacked([self.world(w).sheet_vertices() for w in range(self.n_worlds)])

    def particles(self):
        return _stacked([self.world(w).particles() for w in range(self.n_worlds)])

    def diagnostics(self) -> list[Diagnostics]:
        return [self.world(w).diagnostics() for w in range(self.n_worlds)]


def _stacked(parts: list[np.ndarray]):
    return np.stack(parts) if len({np.shape(p) for p in parts}) == 1 else parts


class SerialBatch(Batch):
    """The batch of a backend without the ``batch`` capability: its one-world simulations,
    stepped one after another (every world exactly as alone)."""

    def __init__(self, sims: Sequence[Simulation]):
        self.sims = list(sims)
        if not self.sims:
            raise SceneError("a batch needs at least one world")
        self.backend = self.sims[0].backend
        self.scenes = [s.scene for s in self.sims]
        self.settings = self.sims[0].settings
        self.steps_taken = self.sims[0].steps_taken

    @property
    def dt(self) -> float:
        return self.sims[0].dt

    def world(self, k: int) -> Simulation:
        if not 0 <= k < self.n_worlds:
            raise IndexError(f"world {k} outside 0..{self.n_worlds - 1}")
        return self.sims[k]

    def step(self, n: int = 1) -> None:
        for s in self.sims:
            s.step(n)
        self.steps_taken += int(n)

    def set_roll_stage(self, stages) -> None:
        for s, k in zip(self.sims, np.broadcast_to(np.asarray(stages, int), (self.n_worlds,))):
            s.set_roll_stage(int(k))

    def set_hand_pose(self, R, p, worlds=None) -> None:
        ws = self._worlds(worlds)
        R = np.broadcast_to(np.asarray(R, float), (len(ws), 3, 3))
        p = np.broadcast_to(np.asarray(p, float), (len(ws), 3))
        for k, w in enumerate(ws):
            self.sims[w].set_hand_pose(R[k], p[k])

    def release_particles(self, worlds=None) -> None:
        for w in self._worlds(worlds):
            self.sims[w].release_particles()

    def engage_grip(self, worlds=None) -> None:
        for w in self._worlds(worlds):
            self.sims[w].engage_grip()

    def load_worlds(self, states: dict[int, dict]) -> None:
        for w, state in states.items():
            self.sims[w].set_state(state)


# The coarser sheets every scooping backend offers as fidelity levels (rings x vertices per ring).
MESH_LEVELS: dict[str, dict[str, Any]] = {
    "medium": {"hand.sheet.rings": 3, "hand.sheet.rim_steps": 36},
    "coarse": {"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24},
}


class Backend(ABC):
    """An engine: its name, version, capabilities and default numerical settings."""

    name: ClassVar[str]
    CAPABILITIES: ClassVar[frozenset[str]]  # effects (xsim.scene.EFFECTS) and FEATURES
    # Measured limits of the engine on the shared contract (see tests/backends): claim -> why,
    # with the number. A contract test that a backend lists here is expected to fail (xfail).
    KNOWN_LIMITS: ClassVar[dict[str, str]] = {}
    # Contract claims too slow for the default test run on two CPU cores (measured): -m slow.
    SLOW_CLAIMS: ClassVar[frozenset[str]] = frozenset()
    # Cheaper fidelity levels of a scoop rollout, as data (xsim.optimize.fidelity): level ->
    # {dotted scene key: value}, "faithful" (no updates) implied; and the level
    # ``--fidelity cheap|multi`` searches on by default (None: the backend has none; then
    # NO_CHEAP_LEVEL says why, e.g. a fidelity study in which no level ranked like faithful).
    FIDELITY_LEVELS: ClassVar[dict[str, dict[str, Any]]] = {}
    DEFAULT_CHEAP_LEVEL: ClassVar[str | None] = None
    NO_CHEAP_LEVEL: ClassVar[str] = ""
    # A hand model other than the sheet measured otherwise: hand -> (its default level or None,
    # why). A hand not listed takes DEFAULT_CHEAP_LEVEL.
    CHEAP_LEVEL_BY_HAND: ClassVar[dict[str, tuple[str | None, str]]] = {}

    @classmethod
    @abstractmethod
    def version(cls) -> str: ...

    @classmethod
    @abstractmethod
    def default_settings(cls) -> dict[str, Any]: ...

    @classmethod
    def can(cls, name: str) -> bool:
        """Whether this backend has the effect or feature ``name``."""
        if name not in EFFECTS and name not in FEATURES:
            raise ValueError(f"unknown capability {name!r}; effects: {', '.join(EFFECTS)}; "
                             f"features: {', '.join(FEATURES)}")
        return name in cls.CAPABILITIES

    @classmethod
    def require(cls, feature: str, what: str) -> None:
        """A one-line SceneError unless the backend has ``feature`` (``what`` asked for it)."""
        if not cls.can(feature):
            raise SceneError(f"{what}: backend '{cls.name}' lacks the '{feature}' capability "
                             "(xsim backends lists who has it)")

    @classmethod
    def check_effects(cls, scene: Scene) -> None:
        missing = [e for e in scene.effects.enabled() if e not in cls.CAPABILITIES]
        if missing:
            raise SceneError(
                f"backend '{cls.name}' cannot simulate effect(s) {', '.join(missing)}; "
                f"it can: {', '.join(e for e in EFFECTS if e in cls.CAPABILITIES)}"
            )

    @classmethod
    def settings_for(cls, scene: Scene, **overrides: Any) -> dict:
        """The settings a build of ``scene`` uses: defaults, the scene's, then ``overrides``."""
        settings = merge_settings(cls.default_settings(), scene, cls.name)
        settings.update(overrides)
        return settings

    @classmethod
    def check_settings(cls, **settings: Any) -> None:
        """Raise ``SceneError`` (a bad value) or ``BackendUnavailable`` (e.g. a device this
        machine lacks) where ``settings`` over the defaults cannot build here; before any
        rollout, so a study refuses at once. None to check by default."""

    @classmethod
    def phase1_overrides(cls, scene: Scene) -> dict:
        """Settings that a batched scoop's phase 1 (each roll bucket's single-world roll, later
        loaded into the batch) runs with instead of the scene's: none by default (Warp: its
        ``roll_device``)."""
        return {}

    @classmethod
    def build(cls, scene: Scene | Sequence[Scene], **overrides: Any) -> Simulation | Batch:
        """One scene: a ``Simulation``. A sequence of scenes: a ``Batch`` of that many worlds."""
        if not isinstance(scene, Scene):
            return cls.build_batch(scene, **overrides)
        cls.check_effects(scene)
        if scene.hand.model == "spoon":
            if not cls.can("spoon"):
                can = [n for n in REGISTRY if n != cls.name and _declares(n, "spoon")]
                raise SceneError(f"backend '{cls.name}' cannot build hand.model = 'spoon' (the rigid spoon); "
                                 f"backends that can: {', '.join(can) or 'none'}")
            return cls._build_spoon(scene, cls.settings_for(scene, **overrides))
        return cls._build(scene, cls.settings_for(scene, **overrides))

    @classmethod
    def _build_spoon(cls, scene: Scene, settings: dict) -> Simulation:
        """A ``Simulation`` of a scene with ``hand.model = "spoon"`` (backends with ``spoon``)."""
        raise SceneError(f"backend '{cls.name}' cannot build hand.model = 'spoon' (the rigid spoon)")

    @classmethod
    def build_batch(cls, scenes: Sequence[Scene], **overrides: Any) -> Batch:
        """W worlds; with the ``batch`` capability in one engine, else a ``SerialBatch``."""
        scenes = list(scenes)
        if not scenes:
            raise SceneError("a batch needs at least one scene")
        return SerialBatch([cls.build(s, **overrides) for s in scenes])

    @classmethod
    @abstractmethod
    def _build(cls, scene: Scene, settings: dict) -> Simulation: ...


# Backends are imported only when asked for: name -> "module:Class".
REGISTRY: dict[str, str] = {
    "mujoco": "xsim.backends.mujoco:MujocoBackend",
    "warp": "xsim.backends.warp:WarpBackend",
    "pybullet": "xsim.backends.pybullet:PybulletBackend",
    "static": "xsim.backends.static:StaticBackend",
    "newton": "xsim.backends.newton:NewtonBackend",
    "mujoco-warp": "xsim.backends.mujoco_warp:MujocoWarpBackend",
}

# The pip requirement that brings each backend's engine where it is not a core dependency.
INSTALL_EXTRA: dict[str, str] = {"newton": "xsim[newton]"}


def _declares(name: str, capability: str) -> bool:
    """Whether registered backend ``name`` has ``capability``, False where it is not installed."""
    try:
        return get_backend(name).can(capability)
    except BackendUnavailable:
        return False


def registered_backends() -> list[str]:
    return list(REGISTRY)


def get_backend(name: str) -> type[Backend]:
    if name not in REGISTRY:
        raise SceneError(f"unknown backend '{name}'; registered: {', '.join(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as err:
        raise BackendUnavailable(f"backend '{name}' is not installed here: {err} (pip install "
                                 f"'{INSTALL_EXTRA.get(name, 'xsim')}')") from None


def backend_versions(names: list[str]) -> dict:
    """Version and default settings of each named backend (or why it is unavailable)."""
    out = {}
    for name in names:
        try:
            b = get_backend(name)
            out[name] = {"version": b.version(), "default_settings": b.default_settings()}
        except BackendUnavailable as err:
            out[name] = {"version": None, "unavailable": str(err)}
    return out


def installed_backends() -> list[str]:
    out = []
    for name in REGISTRY:
        try:
            get_backend(name)
        except BackendUnavailable:
            continue
        out.append(name)
    return out
