"""The backend protocol: one small interface every engine implements.

    backend = get_backend("mujoco")          # imported only now
    sim = backend.build(scene)               # refuses effects it cannot do
    sim.set_roll_stage(k); sim.step(n)       # staged roll links, n steps of settings["dt"]
    sim.sheet_vertices(); sim.particles(); sim.set_hand_pose(R, p); sim.diagnostics()

A backend translates the scene into its engine and back. Physics decisions shared by all
backends (the stage schedule, the metrics, what "stable" means) live outside the backends
(``xsim.rollout``, ``xsim.metrics``). Where a backend must deviate from the abstract sheet (a
stiffness cap, a coarser contact model) it says so in ``Simulation.deviations``.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..hand_models import Hand, reference_energy
from ..scene import EFFECTS, Scene, SceneError

__all__ = [
    "Backend",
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


class Simulation(ABC):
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
        """Hand-frame places of the grip ring at ``stage``: on the ideal cone of that stage's
        overlap (the pre-cone at stage 0). The mount rolls the sheet's inner ring with the
        links, as the real hand's frame and rollers do; scenes without ``hand.grip`` hold only
        the apex and leave the whole shape to the sheet."""
        from ..hand_models import ideal_cone

        grip = self.hand.mount.grip
        if stage == 0:
            return self.hand.start_positions(self.scene.hand.precone_slope)[grip]
        cone = ideal_cone(stage * self.hand.schedule.step_rad, self.hand.mesh.radius)
        return cone.positions(self.hand.mesh)[grip]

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

    def _max_penetration(self) -> float:
        return 0.0

    def _engine_warnings(self) -> list[str]:
        return []

    # ---- shared ------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return float(self.settings["dt"])

    @property
    def time(self) -> float:
        return self.steps_taken * self.dt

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
        """(P, 3) world start centres of the scene's balls: layers above the cone's opening.

        Shared by every backend so that all of them drop the same balls from the same places:
        a sunflower pattern inside the ideal rim, layers 1.1 diameters apart, starting
        ``drop_height`` above the rim plane, with a seeded jitter of 0.5 mm.
        """
        b = self.scene.balls
        if b is None:
            return np.zeros((0, 3))
        if self.scene.container is not None:
            return container_start_positions(self.scene)
        rng = np.random.default_rng(b.seed)
        r_ball = b.diameter / 2
        cone = self.hand.cone
        usable = max(cone.rim_diameter / 2 - 1.2 * r_ball, 0.0)
        per_layer = max(1, int((usable / (1.1 * r_ball)) ** 2 * 0.8))
        out = []
        for i in range(b.count):
            layer, k = divmod(i, per_layer)
            n = min(per_layer, b.count - layer * per_layer)
            rad = usable * np.sqrt((k + 0.5) / n)
            ang = k * np.pi * (3 - np.sqrt(5))
            z = cone.depth + b.drop_height + layer * 1.1 * b.diameter
            out.append((rad * np.cos(ang), rad * np.sin(ang), z))
        x = np.asarray(out) + rng.uniform(-5e-4, 5e-4, size=(b.count, 3))
        return self.hand_to_world(x)

    def link_gaps(self) -> np.ndarray:
        if self.stage == 0:
            return np.zeros(0)
        x = self.sheet_vertices()
        pairs = self.hand.schedule.stages[self.stage - 1]
        return np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)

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


def container_start_positions(scene: Scene) -> np.ndarray:
    """(P, 3) world start centres of balls poured into the scene's container: a seeded random
    loose packing, in layers 1.05 diameters apart from just above the inner floor, each ball at
    least one radius plus 1 mm inside the wall of its layer. They fall and settle once released
    (the rollout's settling phase)."""
    b, c = scene.balls, scene.container_model()
    rng = np.random.default_rng(b.seed)
    r = b.diameter / 2
    out: list[np.ndarray] = []
    z = c.base_thickness + r + 1e-3
    while len(out) < b.count:
        # walls flare outwards: the narrowest section a ball spans is at its bottom
        s = float(np.clip(c.level_frac(z - r), 0.0, 1.0))
        ring = c.inner_ring(s, n=256)[:, :2]
        centre = ring.mean(axis=0)
        # the largest disc about the ring's centre that stays inside the wall
        reach = np.min(np.linalg.norm(ring - centre, axis=1)) - r - 1e-3
        layer: list[np.ndarray] = []
        for _ in range(2000):
            if len(out) + len(layer) >= b.count or reach <= 0:
                break
            p = centre + rng.uniform(-reach, reach, 2)
            if np.linalg.norm(p - centre) > reach:
                continue
            if all(np.linalg.norm(p - q[:2]) >= 2.02 * r for q in layer):
                layer.append(np.array([p[0], p[1], z]))
        if not layer:
            z += 1.05 * b.diameter
            if z > 10 * c.height + 0.5:
                raise SceneError(f"cannot place {b.count} balls of {b.diameter * 1e3:g} mm in {c.name}")
            continue
        out += layer
        z += 1.05 * b.diameter
    return np.asarray(out[: b.count])


class Backend(ABC):
    """An engine: its name, version, capabilities and default numerical settings."""

    name: ClassVar[str]
    CAPABILITIES: ClassVar[frozenset[str]]

    @classmethod
    @abstractmethod
    def version(cls) -> str: ...

    @classmethod
    @abstractmethod
    def default_settings(cls) -> dict[str, Any]: ...

    @classmethod
    def check_effects(cls, scene: Scene) -> None:
        missing = [e for e in scene.effects.enabled() if e not in cls.CAPABILITIES]
        if missing:
            raise SceneError(
                f"backend '{cls.name}' cannot simulate effect(s) {', '.join(missing)}; "
                f"it can: {', '.join(e for e in EFFECTS if e in cls.CAPABILITIES)}"
            )

    @classmethod
    def build(cls, scene: Scene, **overrides: Any) -> Simulation:
        cls.check_effects(scene)
        settings = merge_settings(cls.default_settings(), scene, cls.name)
        settings.update(overrides)
        return cls._build(scene, settings)

    @classmethod
    @abstractmethod
    def _build(cls, scene: Scene, settings: dict) -> Simulation: ...


# Backends are imported only when asked for: name -> "module:Class".
REGISTRY: dict[str, str] = {
    "mujoco": "xsim.backends.mujoco:MujocoBackend",
    "warp": "xsim.backends.warp:WarpBackend",
    "pybullet": "xsim.backends.pybullet:PybulletBackend",
}


def registered_backends() -> list[str]:
    return list(REGISTRY)


def get_backend(name: str) -> type[Backend]:
    if name not in REGISTRY:
        raise SceneError(f"unknown backend '{name}'; registered: {', '.join(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as err:
        raise BackendUnavailable(f"backend '{name}' is not installed here: {err}") from None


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
